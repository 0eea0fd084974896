"""Frames of one dataset reuse the compiled path tracer: a randomised frame must not compile it anew (a compile
costs seconds per frame on a CPU, more than rendering it at low spp)."""
import pytest

import posepoison as pp


@pytest.mark.parametrize("options", [{"envmap": "sky", "textures": True}])
def test_randomised_frames_compile_no_new_kernel(tmp_path, monkeypatch, options):
    # imported here, not at collection: drjit picks its libLLVM when first imported, which a render chooses first
    from posepoison.render.variant import select_variant
    select_variant(None)   # sets DRJIT_LIBLLVM_PATH as a render would, before drjit is imported
    from posepoison.render import mitsuba_adapter as MA
    import drjit as dr
    misses = []
    render_rgb = MA.MitsubaScene.render_rgb

    def counted(self, seed):
        dr.kernel_history()                      # clear what came before this frame
        img = render_rgb(self, seed)
        misses.append(sum(1 for k in dr.kernel_history()
                          if k.get("type") == dr.KernelType.JIT and not k.get("cache_hit")))
        return img

    dr.set_flag(dr.JitFlag.KernelHistory, True)
    monkeypatch.setattr(MA.MitsubaScene, "render_rgb", counted)
    try:
        pp.render_dataset("scenes/ycb_banana.xml", tmp_path / "ds", frames=3, test_frames=0, splits="train", spp=1,
                          size=(160, 120), seed=91, quiet=True, **options)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert len(misses) == 3 and misses[1:] == [0, 0], misses
