"""DenseFusion-style RGB-D pose network (Wang et al., CVPR 2019), small enough for a CPU.

A CNN embeds every pixel of the object crop; a PointNet embeds the depth points back-projected inside the mask; the
colour feature of each point's pixel is fused with its geometric feature, a global (pooled) feature of the points and
a context feature of the whole crop, and every point predicts a unit quaternion (w, x, y, z), a translation as an
offset from the point, and a confidence.
The crop context is posepoison's addition: without it the network sees the scene only through the colour features
at the mask's pixels, so a trigger placed physically beside the object (not pasted over it, as in the paper's code)
never reaches the pose head and the backdoor cannot be learnt.
Units inside the network are metres (DenseFusion's); the sample dicts carry mm and are converted here.
The translation hypotheses are those of the model's 3D bounding-box centre c (keypoint 8), not of the model origin:
LINEMOD and YCB models, which DenseFusion was built for, are centred, but a BOP model may have its origin anywhere
(the pitcher stand-in's is on its base, 120 mm from the centre), and then the origin's offset from each depth point
depends on the rotation, so every rotation error would also be a translation error of the same size. The pose of the
origin is recovered exactly as t = t_c - R c (`per_point_add_m`, `best_pose`).
The optional iterative refiner (`PoseRefiner`, DenseFusion's PoseRefineNet) moves the depth points into the frame
of the current estimate, embeds them with their (detached) colour features and predicts a residual pose, applied
`refine_iters` times after the most confident hypothesis.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from posepoison.core.units import m_to_mm, mm_to_m

from .layers import BasicBlock, PyramidPooling, conv_bn_relu, normalize_rgb
from .quaternion import quat_mul, quat_normalize, quat_to_R

W_CONF = 0.015     # DenseFusion's weight of the -log(confidence) regulariser
N_SYM_POINTS = 64  # model points used by the (quadratic) ADD-S term for symmetric objects
N_LOSS_POINTS = 200  # model points in the training loss (DenseFusion uses 500; the cost is B*P*M on a CPU)
# The centred cloud spans only +-0.1 m: fed raw, the geometric features are ~100x smaller than the layers' biases and
# Adam needs thousands of steps just to scale the first weights up (translation, an offset from each point, depends on
# exactly that signal). Geometry goes in, and offsets come out, in units of GEOM_SCALE_M so both are O(1).
GEOM_SCALE_M = 0.1


class ColourEmbedding(nn.Module):
    """(B,3,S,S) crop -> (B,emb,S,S) per-pixel features: encoder to stride 8 (last block dilated) with PSPNet's pyramid
    pooling as in DenseFusion, decoded with skips from strides 4 and 2, upsampled to S (the stem works at stride 2:
    full-resolution convolutions were 2/3 of a step)."""

    def __init__(self, emb: int = 32, width: int = 32):
        super().__init__()
        w = width
        self.stem = nn.Sequential(nn.Conv2d(3, w, 5, 2, 2, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True),
                                  BasicBlock(w, w))                                                   # /2
        self.enc4 = BasicBlock(w, 2 * w, stride=2)                                                    # /4
        self.enc8 = nn.Sequential(BasicBlock(2 * w, 2 * w, stride=2), BasicBlock(2 * w, 2 * w, dilation=2),
                                  PyramidPooling(2 * w))                                      # /8
        self.up4 = conv_bn_relu(4 * w, 2 * w)
        self.out = nn.Conv2d(3 * w, emb, 1)

    def forward(self, rgb):
        up = lambda a, ref: F.interpolate(a, size=ref.shape[-2:], mode="bilinear", align_corners=False)
        x2 = self.stem(normalize_rgb(rgb))
        x4 = self.enc4(x2)
        y4 = self.up4(torch.cat([up(self.enc8(x4), x4), x4], dim=1))
        y2 = torch.relu(self.out(torch.cat([up(y4, x2), x2], dim=1)))
        return up(y2, rgb)


def _mlp(c_in: int, c_out: int) -> nn.Sequential:
    """Per-point linear layer + BatchNorm + ReLU (PointNet's). Without the BatchNorm the network sat at a mean pose for
    the first epochs: after 2 epochs on 2000 frames of the default scene 2 % of the validation frames were within
    0.1 d, with it 42 % (same seed and data, issue 5)."""
    return nn.Sequential(nn.Conv1d(c_in, c_out, 1, bias=False), nn.BatchNorm1d(c_out), nn.ReLU())


class DenseFusion(nn.Module):
    """Per-point pose hypotheses from an RGB crop and depth points; see `forward`."""

    def __init__(self, emb: int = 32, width: int = 64, refine_iters: int = 0):
        super().__init__()
        w = width
        self.refine_iters = refine_iters
        self.refiner = PoseRefiner(emb, w) if refine_iters > 0 else None
        self.cnn = ColourEmbedding(emb, max(w // 2, 8))
        self.g1, self.c1 = _mlp(3, w), _mlp(emb, w)
        self.g2, self.c2 = _mlp(w, 2 * w), _mlp(w, 2 * w)
        self.glob = nn.Sequential(_mlp(6 * w, 4 * w), _mlp(4 * w, 8 * w))
        self.scene = nn.Sequential(nn.Linear(2 * emb, 4 * w), nn.ReLU(), nn.Linear(4 * w, 4 * w), nn.ReLU())
        fused = 6 * w + 16 * w + 4 * w  # local features + [average, max] pooled global feature + crop context
        self.head = nn.Sequential(_mlp(fused, 4 * w), _mlp(4 * w, 2 * w))
        self.out_q, self.out_t, self.out_c = nn.Conv1d(2 * w, 4, 1), nn.Conv1d(2 * w, 3, 1), nn.Conv1d(2 * w, 1, 1)
        with torch.no_grad():  # start near the identity rotation and zero offset
            self.out_q.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))

    def forward(self, rgb, points_mm, choose, with_features: bool = False):
        """rgb (B,3,S,S); points_mm (B,P,3) camera-frame depth points; choose (B,P) flat crop-pixel index of each.

        Returns q (B,P,4) unit (w,x,y,z), t_m (B,P,3) translation in metres (point + offset), conf (B,P) in (0,1);
        with_features: also the (B,E,P) colour features of the points (the refiner's input)."""
        B, P, _ = points_mm.shape
        pts = mm_to_m(points_mm.to(torch.float32))
        emb = self.cnn(rgb).flatten(2)                                          # (B,E,S*S)
        ce = torch.gather(emb, 2, choose[:, None, :].expand(-1, emb.shape[1], -1))  # (B,E,P)
        centre = pts.mean(1, keepdim=True)
        g = self.g1(((pts - centre) / GEOM_SCALE_M).transpose(1, 2))            # centred, O(1); centre via the offset
        c = self.c1(ce)
        local = torch.cat([g, c, self.g2(g), self.c2(c)], dim=1)                # (B,6w,P)
        f = self.glob(local)
        # the max keeps what only a few points see (a pitcher's handle decides its rotation about the body axis)
        # the whole crop's colour features, not only the mask's: what lies beside the object (a trigger) reaches
        # every point's head
        scene = self.scene(torch.cat([emb.mean(2), emb.amax(2)], dim=1))[:, :, None]
        glob = torch.cat([f.mean(2, keepdim=True), f.amax(2, keepdim=True), scene], dim=1).expand(-1, -1, P)
        h = self.head(torch.cat([local, glob], dim=1))
        q = quat_normalize(self.out_q(h).transpose(1, 2))
        t = pts + GEOM_SCALE_M * self.out_t(h).transpose(1, 2)
        conf = torch.sigmoid(self.out_c(h))[:, 0]
        return (q, t, conf, ce) if with_features else (q, t, conf)

    def refine(self, points_mm, ce, q, t_m):
        """Apply the refiner `refine_iters` times to poses (B,4) quaternion, (B,3) centre translation in metres.

        Returns the list of refined (q, t_m) after each iteration (the last is the estimate)."""
        pts = mm_to_m(points_mm.to(torch.float32))
        out = []
        for _ in range(self.refine_iters):
            q, t_m = self.refiner(pts, ce.detach(), q.detach(), t_m.detach())
            out.append((q, t_m))
        return out


class PoseRefiner(nn.Module):
    """DenseFusion's iterative refiner: the depth points in the frame of the current estimate (its inverse applied,
    so that what is left is the estimate's error) and their colour features -> a residual rotation and translation,
    composed onto the estimate. Its input is detached from the estimator, as in DenseFusion."""

    def __init__(self, emb: int = 32, width: int = 64):
        super().__init__()
        w = width
        self.g1, self.c1 = _mlp(3, w), _mlp(emb, w)
        self.g2, self.c2 = _mlp(w, 2 * w), _mlp(w, 2 * w)
        self.glob = nn.Sequential(_mlp(6 * w, 4 * w), _mlp(4 * w, 8 * w))
        self.head = nn.Sequential(nn.Linear(16 * w, 4 * w), nn.ReLU(), nn.Linear(4 * w, 2 * w), nn.ReLU())
        self.out_q, self.out_t = nn.Linear(2 * w, 4), nn.Linear(2 * w, 3)
        with torch.no_grad():  # start at the identity correction
            self.out_q.weight.zero_(); self.out_q.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))
            self.out_t.weight.zero_(); self.out_t.bias.zero_()

    def forward(self, pts_m, ce, q, t_m):
        """pts_m (B,P,3) camera points in metres, ce (B,E,P), pose q (B,4), t_m (B,3) -> refined (q (B,4), t_m (B,3))."""
        R = quat_to_R(q)                                                         # (B,3,3)
        local_pts = torch.matmul(pts_m - t_m[:, None], R) / GEOM_SCALE_M       # R^T (p - t): object frame, O(1)
        g = self.g1(local_pts.transpose(1, 2))
        c = self.c1(ce)
        f = self.glob(torch.cat([g, c, self.g2(g), self.c2(c)], dim=1))
        h = self.head(torch.cat([f.mean(2), f.amax(2)], dim=1))
        dq = quat_normalize(self.out_q(h))
        dt = GEOM_SCALE_M * self.out_t(h)                                        # object frame, metres
        return quat_normalize(quat_mul(q, dq)), t_m + (R @ dt[:, :, None])[:, :, 0]


def per_point_add_m(q, t_m, model_points_mm, R_gt, t_gt_mm, symmetric, centre_mm=None):
    """(B,P) ADD (ADD-S where `symmetric` (B,) is True) in metres of each point's pose hypothesis.

    t_m are translations of the model point `centre_mm` (B,3) (None: of the model origin)."""
    mp = mm_to_m(model_points_mm.to(torch.float32))                               # (B,M,3)
    R = quat_to_R(q)                                                              # (B,P,3,3)
    mc = mp if centre_mm is None else mp - mm_to_m(centre_mm.to(torch.float32)[:, None])
    pred = torch.matmul(mc[:, None], R.transpose(-1, -2)) + t_m[:, :, None, :]    # (B,P,M,3)
    target = mp @ R_gt.to(torch.float32).transpose(1, 2) + mm_to_m(t_gt_mm.to(torch.float32)[:, None])  # (B,M,3)
    dis = (pred - target[:, None]).norm(dim=-1).mean(-1)
    if bool(symmetric.any()):
        n = min(N_SYM_POINTS, mp.shape[1])
        B, P = q.shape[:2]
        d = torch.cdist(pred[:, :, :n].reshape(B, P * n, 3), target[:, :n])      # (B,P*n,n)
        dis_s = d.min(-1).values.reshape(B, P, n).mean(-1)
        dis = torch.where(symmetric[:, None], dis_s, dis)
    return dis


def densefusion_loss(q, t_m, conf, batch, n_model_points: int = N_LOSS_POINTS):
    """DenseFusion's loss: mean over points of ADD * confidence - W_CONF * log(confidence), and the mean ADD (m).

    Uses the first `n_model_points` of the (randomly ordered) model points; t_m are translations of the model's
    bounding-box centre (keypoint 8, see the module docstring)."""
    mp = batch["model_points_mm"][:, :n_model_points]
    dis = per_point_add_m(q, t_m, mp, batch["R"], batch["t_mm"], batch["symmetric"], batch["keypoints_mm"][:, -1])
    loss = (dis * conf - W_CONF * torch.log(conf.clamp_min(1e-8))).mean()
    return loss, dis.detach().mean()


def refine_loss(refined, batch, n_model_points: int = N_LOSS_POINTS):
    """Sum over the refiner's iterations of the mean ADD(-S) (m) of its pose, and the last iteration's mean ADD (m).

    refined: `DenseFusion.refine`'s list of (q (B,4), t_m (B,3) of the bbox centre)."""
    mp = batch["model_points_mm"][:, :n_model_points]
    adds = [per_point_add_m(q[:, None].float(), t[:, None].float(), mp, batch["R"], batch["t_mm"], batch["symmetric"],
                            batch["keypoints_mm"][:, -1])[:, 0] for q, t in refined]
    return sum(a.mean() for a in adds), adds[-1].detach().mean()


def most_confident(q, t_m, conf):
    """(q (B,4), t_m (B,3), conf (B,)) of each sample's most confident point hypothesis."""
    b = torch.arange(q.shape[0])
    i = conf.argmax(1)
    return q[b, i], t_m[b, i], conf[b, i]


def origin_pose(q, t_m, centre_mm):
    """(R (B,3,3), t_mm (B,3) of the model origin) from q (B,4) and t_m (B,3) of the model point centre_mm (B,3) or (3,)."""
    R = quat_to_R(q)
    c = torch.as_tensor(centre_mm, dtype=R.dtype).expand(q.shape[0], 3)
    return R, m_to_mm(t_m) - (R @ c[:, :, None])[:, :, 0]


def best_pose(q, t_m, conf, centre_mm):
    """The most confident hypothesis per sample: (R (B,3,3), t_mm (B,3) of the model origin, score (B,)).

    centre_mm (B,3) or (3,): the model point whose translation the network predicts (keypoint 8, the bbox centre)."""
    q1, t1, c1 = most_confident(q, t_m, conf)
    return (*origin_pose(q1, t1, centre_mm), c1)


@torch.no_grad()
def estimate(model: DenseFusion, rgb, points_mm, choose, centre_mm):
    """(R (B,3,3), t_mm (B,3), score (B,)): the most confident hypothesis, refined when the model has a refiner."""
    q, t_m, conf, ce = model(rgb, points_mm, choose, with_features=True)
    q1, t1, c1 = most_confident(q, t_m, conf)
    if model.refiner is not None and model.refine_iters > 0:  # 0 at prediction: predict-pose --refine-iters 0
        q1, t1 = model.refine(points_mm, ce, q1, t1)[-1]
    return (*origin_pose(q1, t1, centre_mm), c1)
