"""Where posepoison caches converted meshes, object layers and the built-in distractor set: $POSEPOISON_CACHE, else
~/.cache/posepoison. Entries are keyed by content, so any process may share the folder."""
from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """The cache folder ($POSEPOISON_CACHE or ~/.cache/posepoison); not created here."""
    return Path(os.environ.get("POSEPOISON_CACHE", Path.home() / ".cache" / "posepoison"))
