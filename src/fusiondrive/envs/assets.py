"""Offline handling of MetaDrive's 3D assets.

MetaDrive 0.4.3 ships without ``metadrive/assets``. On the first engine start,
``BaseEngine.try_pull_asset()`` downloads ``assets.zip`` from GitHub when ``assets/version.txt``
(must read ``0.4.3``) or the grass texture is missing; offline that raises ``URLError``. If
another process died while holding ``assets.lock``, MetaDrive instead waits forever for the
version file. Headless physics, lidar, the IDM policy and the pygame top-down view use none of
the assets (only Panda3D camera rendering does), so when the assets are absent we make the pull
a no-op and refuse 3D rendering with a clear error instead.
"""

from __future__ import annotations

import os
from pathlib import Path

from fusiondrive.errors import UserError

METADRIVE_VERSION = "0.4.3"
# The file MetaDrive itself checks besides version.txt (metadrive/engine/asset_loader.py).
_PROBE_TEXTURE = Path("textures") / "grass1" / "GroundGrassGreen002_COL_1K.jpg"

_patched = False


def metadrive_root() -> Path:
    """The installed ``metadrive`` package directory (found without starting anything)."""
    import metadrive

    return Path(metadrive.__file__).resolve().parent


def assets_available(root: Path | None = None) -> bool:
    """True when MetaDrive would consider its assets present and up to date (no download)."""
    assets = (root or metadrive_root()) / "assets"
    version_file = assets / "version.txt"
    if not version_file.is_file():
        return False
    if version_file.read_text().strip() != METADRIVE_VERSION:
        return False
    return (assets / _PROBE_TEXTURE).is_file()


def remove_stale_asset_lock(root: Path | None = None) -> bool:
    """Delete ``assets.lock`` only if no live process holds it; returns True if it was removed.

    MetaDrive takes the lock with ``filelock`` (an OS-level ``flock``). If we can acquire it
    without waiting, nobody is downloading, so the file is a leftover from a killed process.
    A lock held by a live process is left alone.
    """
    import filelock

    lock_path = (root or metadrive_root()) / "assets.lock"
    if not lock_path.exists():
        return False
    probe = filelock.FileLock(str(lock_path), timeout=0)
    try:
        probe.acquire()
    except filelock.Timeout:
        return False
    try:
        lock_path.unlink(missing_ok=True)
    finally:
        probe.release()
    return True


def _skip_asset_pull() -> None:
    """Replacement for ``BaseEngine.try_pull_asset`` when the assets are absent (see module doc)."""


def ensure_offline_assets() -> bool:
    """Make MetaDrive engine creation never touch the network and never wait on the asset lock.

    Call before creating any MetaDrive env. Returns True when the real assets are installed
    (then nothing is patched). Idempotent.
    """
    global _patched
    if assets_available():
        return True
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    remove_stale_asset_lock()
    if not _patched:
        from metadrive.engine.base_engine import BaseEngine

        BaseEngine.try_pull_asset = staticmethod(_skip_asset_pull)
        _patched = True
    return False


def require_render_assets(feature: str) -> None:
    """Raise UserError when ``feature`` needs Panda3D rendering but the 3D assets are missing."""
    if not assets_available():
        raise UserError(
            f"{feature} needs MetaDrive's 3D assets, which are not installed; run "
            f"`python -m metadrive.pull_asset` with network access (or copy assets/ into "
            f"{metadrive_root()}), or use the headless modalities state/lidar/bev"
        )
