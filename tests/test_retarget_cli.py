"""`wh0 retarget robot-to-mano / mano-to-robot` on .npz files."""
import numpy as np
import pytest

from wh0_jax import retarget as R
from wh0_jax.retarget import cli


def test_cli_round_trip_on_npz(tmp_path, capsys):
    lo, hi = R.limits()
    q = (lo + (hi - lo) * np.random.default_rng(0).uniform(size=(8, 8, 6))).astype(np.float32)
    src, mid, out = tmp_path / "q.npz", tmp_path / "pose.npz", tmp_path / "q2.npz"
    np.savez(src, q=q, episode=np.arange(8))
    assert cli.main(["robot-to-mano", str(src), str(mid)]) == 0
    z = np.load(mid)
    assert z["pose"].shape == (8, 8, 48) and (z["episode"] == np.arange(8)).all()
    assert cli.main(["mano-to-robot", str(mid), str(out), "--batch", "32"]) == 0
    z = np.load(out)
    assert z["q"].shape == (8, 8, 6) and z["tip_error_m"].shape == (8, 8)
    assert np.abs(z["q"] - q).mean() < 0.02
    assert "frames" in capsys.readouterr().out


def test_cli_errors_name_the_file_and_key(tmp_path):
    p = tmp_path / "bad.npz"
    np.savez(p, q=np.zeros((4, 5)))
    with pytest.raises(SystemExit, match=r"bad.npz\['q'\] has shape \(4, 5\)"):
        cli.main(["robot-to-mano", str(p), str(tmp_path / "o.npz")])
    with pytest.raises(SystemExit, match="no array 'pose'"):
        cli.main(["mano-to-robot", str(p), str(tmp_path / "o.npz")])
