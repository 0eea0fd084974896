"""The procedural stand-in models: the committed files are what the code makes, and they are sound meshes."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

COMMITTED = Path(__file__).resolve().parents[1] / "scenes" / "standins"
GENERATOR = COMMITTED.parent / "make_standins.py"  # a script, not part of the installed package


def _load_generator():
    spec = importlib.util.spec_from_file_location("make_standins", GENERATOR)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


_gen = _load_generator()
STANDINS, generate_standins = _gen.STANDINS, _gen.generate_standins
OBJ_STANDINS, PLY_STANDINS = _gen.OBJ_STANDINS, _gen.PLY_STANDINS


def _files(st):
    return (st.file,) + st.extra_files


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("standins")
    paths = generate_standins(out)
    return out, paths


def _load_mm(path: Path, unit_to_m: float) -> trimesh.Trimesh:
    """Geometry only, vertices merged by position (OBJ texture seams split them), in millimetres."""
    m = trimesh.load(path, force="mesh", process=False)
    return trimesh.Trimesh(np.asarray(m.vertices) * unit_to_m * 1000.0, np.asarray(m.faces), process=True)


def _diameter(v) -> float:
    h = v[ConvexHull(v).vertices]
    return float(np.sqrt(((h[:, None] - h[None]) ** 2).sum(-1).max()))


def test_generation_is_byte_identical_to_committed_files(generated):
    out, _ = generated
    for st in STANDINS.values():
        for fname in _files(st):
            assert (COMMITTED / fname).exists(), f"{fname} missing from scenes/standins/"
            assert (out / fname).read_bytes() == (COMMITTED / fname).read_bytes(), f"{fname} differs from the code's output"


def test_generation_is_deterministic(generated, tmp_path):
    out, _ = generated
    generate_standins(tmp_path)
    for st in STANDINS.values():
        for fname in _files(st):
            assert (tmp_path / fname).read_bytes() == (out / fname).read_bytes()


def test_returns_mesh_paths(generated):
    out, paths = generated
    assert set(paths) == set(STANDINS) == set(OBJ_STANDINS) | set(PLY_STANDINS)
    for name, p in paths.items():
        assert p == out / STANDINS[name].file and p.exists()


@pytest.mark.parametrize("name", sorted(STANDINS))
def test_meshes_are_closed_outward_and_sized(generated, name):
    out, _ = generated
    st = STANDINS[name]
    m = _load_mm(out / st.file, st.unit_to_m)
    assert 2000 <= len(m.faces) <= 30000
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume > 0
    assert m.area_faces.min() > 1e-4  # mm^2: no degenerate faces
    for shell in m.split(only_watertight=False):
        assert shell.is_watertight and shell.volume > 0
    # normals stored in the file point outward: they agree with the face winding
    raw = trimesh.load(out / st.file, force="mesh", process=False)
    vn = np.asarray(raw.vertex_normals)
    fn = np.asarray(raw.face_normals)
    agree = np.einsum("ij,ij->i", vn[np.asarray(raw.faces)].mean(1), fn)
    assert (agree > 0).mean() > 0.99
    ext = m.extents
    if name == "banana":
        assert _diameter(m.vertices) == pytest.approx(190.0, rel=0.05)
        assert sorted(ext)[0] == pytest.approx(36.0, rel=0.10)
    elif name == "pitcher":
        assert ext[2] == pytest.approx(240.0, rel=0.05)
        assert ext[1] == pytest.approx(140.0, rel=0.05)
        assert m.bounds[0, 2] == pytest.approx(0.0, abs=1e-3)
    elif name == "cat":
        assert _diameter(m.vertices) == pytest.approx(154.5, rel=0.10)
        assert np.allclose(m.bounds.mean(0), 0.0, atol=0.01)
        assert ext[2] == pytest.approx(150.0, rel=0.10)
    elif name == "mouse":
        assert ext == pytest.approx([80.0, 83.0, 30.0], rel=0.03)
        assert m.bounds[0, 2] == pytest.approx(0.0, abs=1e-3)
        assert np.allclose(m.bounds[:, :2].mean(0), 0.0, atol=0.01)
    elif name == "can":  # LINEMOD's can (lm_can/waterer.ply): diameter 201.4 mm, 101 x 182 x 194 mm, bbox-centred
        assert _diameter(m.vertices) == pytest.approx(201.4, rel=0.01)
        assert ext == pytest.approx([101.0, 182.0, 194.0], rel=0.05)
        assert np.allclose(m.bounds.mean(0), 0.0, atol=0.01)
    elif name == "cracker_box":
        assert ext == pytest.approx([60.0, 158.0, 210.0], abs=0.01)
        assert m.bounds[0, 2] == pytest.approx(0.0, abs=1e-3)
    elif name == "rubiks_cube":
        assert ext == pytest.approx([57.0] * 3, abs=0.01)
    elif name == "apple":  # YCB 013 apple: 75 x 75 x 72 mm
        assert ext == pytest.approx([75.0, 75.0, 72.0], rel=0.05)
        assert m.bounds[0, 2] == pytest.approx(0.0, abs=1e-3)


@pytest.mark.parametrize("name", PLY_STANDINS)
def test_ply_layout_has_rgb_without_alpha(generated, name):
    out, _ = generated
    data = (out / STANDINS[name].file).read_bytes()
    header = data[:data.index(b"end_header\n")].decode("ascii").splitlines()
    props = [ln.split()[-1] for ln in header if ln.startswith("property") and "list" not in ln]
    assert header[1] == "format binary_little_endian 1.0"
    assert props == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
    assert "property list uchar int vertex_indices" in header
    assert [ln for ln in header if ln.startswith("property float")] == [f"property float {k}" for k in
                                                                         ["x", "y", "z", "nx", "ny", "nz"]]


@pytest.mark.parametrize("name", OBJ_STANDINS)
def test_obj_references_texture(generated, name):
    out, _ = generated
    obj = (out / f"{name}.obj").read_text()
    assert f"mtllib {name}.mtl" in obj and f"usemtl {name}" in obj
    assert f"map_Kd {name}.png" in (out / f"{name}.mtl").read_text()
    assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / f"{name}.png").stat().st_size < 300_000
    assert (out / f"{name}.obj").stat().st_size < 1_500_000


def _face_images(out, atlas, name):
    """{face: (h, w, 3) RGB} of a box stand-in's texture, cut along the generator's atlas layout."""
    import cv2
    img = cv2.cvtColor(cv2.imread(str(out / f"{name}.png")), cv2.COLOR_BGR2RGB).astype(float)
    rects, shape = atlas
    assert img.shape[:2] == shape
    return {f: img[y:y + h, x:x + w] for f, (x, y, w, h) in rects.items()}


def test_cracker_box_print_shows_its_pose(generated):
    """No face of the print looks the same turned 180 degrees, and opposite faces differ: a pose is observable."""
    out, _ = generated
    faces = _face_images(out, _gen._cracker_atlas(), "cracker_box")
    for f in ("front", "back", "left", "right"):
        assert np.abs(faces[f] - faces[f][::-1, ::-1]).mean() > 10.0, f
    assert np.abs(faces["front"] - faces["back"]).mean() > 20.0
    assert np.abs(faces["left"] - faces["right"]).mean() > 10.0


def test_rubiks_cube_has_six_sticker_colours(generated):
    out, _ = generated
    faces = _face_images(out, _gen._cube_atlas(), "rubiks_cube")
    centres = {f: tuple(img[img.shape[0] // 2, img.shape[1] // 2].astype(int)) for f, img in faces.items()}
    assert len(set(centres.values())) == 6
    for f, img in faces.items():  # 3 x 3 stickers on black: the gaps between them are dark
        assert img[img.shape[0] // 3, :].mean() < img[img.shape[0] // 2, :].mean()


def test_apple_is_red_and_can_light_grey(generated):
    import cv2
    out, _ = generated
    tex = cv2.cvtColor(cv2.imread(str(out / "apple.png")), cv2.COLOR_BGR2RGB).astype(float)
    body = tex[int(0.1 * len(tex)):int(0.85 * len(tex))]   # rows between the cavities and the stem's rows
    assert body[..., 0].mean() > 1.5 * body[..., 1].mean() and body[..., 0].mean() > 1.5 * body[..., 2].mean()
    can = trimesh.load(out / "can.ply", process=False)
    rgb = np.asarray(can.visual.vertex_colors)[:, :3].astype(float)
    assert np.median(rgb, 0) == pytest.approx([198, 190, 186], abs=8)
