import filelock
import pytest

from fusiondrive.envs import assets
from fusiondrive.envs.safe_drive import SafeDriveEnv
from fusiondrive.errors import UserError


def _fake_assets(root, version="0.4.3", texture=True):
    folder = root / "assets"
    (folder / "textures" / "grass1").mkdir(parents=True)
    (folder / "version.txt").write_text(version)
    if texture:
        (folder / "textures" / "grass1" / "GroundGrassGreen002_COL_1K.jpg").write_bytes(b"x")


def test_assets_detection_follows_metadrive_check(tmp_path):
    assert not assets.assets_available(tmp_path)
    complete, stale, partial = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    _fake_assets(complete)
    _fake_assets(stale, version="0.4.2")
    _fake_assets(partial, texture=False)
    assert assets.assets_available(complete)
    assert not assets.assets_available(stale)
    assert not assets.assets_available(partial)


def test_stale_lock_removed_but_held_lock_kept(tmp_path):
    lock_path = tmp_path / "assets.lock"
    lock_path.write_text("")
    assert assets.remove_stale_asset_lock(tmp_path)
    assert not lock_path.exists()

    holder = filelock.FileLock(str(lock_path))
    with holder:
        assert not assets.remove_stale_asset_lock(tmp_path)
        assert lock_path.exists()


def test_pull_is_patched_to_no_op_when_assets_missing():
    if assets.assets_available():
        pytest.skip("real MetaDrive assets are installed; nothing is patched")
    assert assets.ensure_offline_assets() is False
    from metadrive.engine.base_engine import BaseEngine

    BaseEngine.try_pull_asset()  # must neither download nor raise


def test_3d_render_request_without_assets_is_a_user_error():
    if assets.assets_available():
        pytest.skip("real MetaDrive assets are installed")
    with pytest.raises(UserError, match="3D assets") as err:
        SafeDriveEnv(render_mode="human")
    assert "pull_asset" in str(err.value) and "\n" not in str(err.value)
