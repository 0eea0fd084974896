"""Samplers round the requested spp up to their pattern: effective_spp agrees with Mitsuba, and the manifest
records both numbers while the settings (and so the dataset fingerprint) keep the requested one."""
from __future__ import annotations

import pytest

from posepoison.render.sampling import SAMPLERS, effective_spp


def test_known_roundings():
    assert [effective_spp("multijitter", n) for n in (1, 4, 5, 7, 10, 64)] == [1, 4, 6, 8, 12, 64]
    assert [effective_spp("stratified", n) for n in (1, 2, 5, 16)] == [1, 4, 9, 16]
    assert [effective_spp("ldsampler", n) for n in (1, 5, 17, 64)] == [4, 16, 64, 64]
    assert [effective_spp("orthogonal", n) for n in (1, 5, 10, 26)] == [4, 9, 25, 49]
    assert effective_spp("independent", 5) == 5
    with pytest.raises(ValueError, match="choose one of multijitter"):
        effective_spp("sobol", 4)
    with pytest.raises(ValueError, match="at least 1"):
        effective_spp("multijitter", 0)


def test_agrees_with_mitsubas_samplers():
    from posepoison.render.variant import select_variant
    variant, _ = select_variant(None)   # before drjit is imported, as a render does
    import mitsuba as mi
    mi.set_variant(variant)
    level = mi.log_level()
    mi.set_log_level(mi.LogLevel.Error)   # each rounding logs a warning
    try:
        for name in SAMPLERS:
            sampler = mi.load_dict({"type": name})
            for n in range(1, 130):
                sampler.set_sample_count(n)
                assert sampler.sample_count() == effective_spp(name, n), (name, n)
    finally:
        mi.set_log_level(level)


def test_manifest_records_requested_and_effective_spp(tmp_path, monkeypatch):
    from helpers import DEFAULT_SCENE
    from posepoison.render.dataset_job import Job, RenderSettings
    monkeypatch.setattr(Job, "offset_check", lambda self: {})   # 200 projected views, unrelated to spp
    base = Job(RenderSettings(scene=str(DEFAULT_SCENE), out=str(tmp_path / "o"), spp=5)).manifest_base()
    assert (base["spp_requested"], base["spp_effective"], base["settings"]["spp"]) == (5, 6, 5)
