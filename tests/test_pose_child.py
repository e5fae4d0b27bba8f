"""The pose step in a child process (tailorme.app.pose_child): the same standing skin as in
this process, its threads given back, a failed child replaced by the step here, a cancelled
one gone; and ``tailorme fit`` of a posed scan with and without the child."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("anny")

from tailorme.core.io import write_mesh  # noqa: E402

from cli_run import run  # noqa: E402

#: The Anny correspondence, shared with the other tests that pose Anny (built once, 30 s).
CORR = {"TAILORME_CORR_CACHE": str(Path.home() / ".cache" / "tailorme")}

#: Run in a fresh process: the children are forked before PyTorch is imported, as the CLI
#: forks them.
PROBE = r"""
import json, os, sys
import numpy as np
from tailorme.app.pose_child import PoseStepChild
from tailorme.core.template import load_template
from tailorme.errors import InvalidInputError

t = load_template()
skin = np.load(sys.argv[1])
good = PoseStepChild.start(skin, t, "female")
bad = PoseStepChild.start(skin, t, "robot")        # the child fails: the step runs here
gone = PoseStepChild.start(skin, t, "female")
out = {"started": [s is not None for s in (good, bad, gone)]}
gone_dir, gone_pid = gone._dir, gone._pid
gone.cancel()
gone.cancel()                                      # idempotent
try:
    os.waitpid(gone_pid, os.WNOHANG)
    out["gone_reaped"] = False
except ChildProcessError:
    out["gone_reaped"] = True
out["gone_dir_removed"] = not gone_dir.exists()
try:
    bad.result()
except InvalidInputError as exc:
    out["bad_error"] = str(exc)

import torch
from tailorme.register.unpose import unpose_skin

n = torch.get_num_threads()
good.share_cores()
out["threads"] = [n, torch.get_num_threads()]
u = good.result()
out["threads"].append(torch.get_num_threads())
out["in_child"] = u.report.get("in_child_process", False)
out["dir_removed"] = not good._dir.exists()
here = unpose_skin(skin, t, "female")
out["skin_diff_m"] = float(np.abs(u.skin - here.skin).max())
back = np.abs(u.to_posed(u.skin) - here.to_posed(here.skin)).max()
out["posed_diff_m"] = float(back)
out["report_keys_same"] = sorted(set(u.report) - {"in_child_process", "seconds"}) == sorted(
    set(here.report) - {"seconds"})
print(json.dumps(out))
"""


@pytest.fixture(scope="module", autouse=True)
def _corr_cache():
    mp = pytest.MonkeyPatch()
    for k, v in CORR.items():
        mp.setenv(k, v)
    yield
    mp.undo()


@pytest.fixture(scope="module")
def posed_skin(template):
    """A synthetic Anny body, arms raised 45 degrees, in template topology (metres)."""
    from tailorme.register.synthetic import synthetic_scan

    return np.asarray(synthetic_scan(template, "female", 0, topology="anny", yaw_deg=0.0,
                                     arm_abduction_deg=45.0).truth_posed, dtype=np.float64)


def test_pose_step_child_is_the_step_in_this_process(tmp_path, posed_skin):
    np.save(tmp_path / "skin.npy", posed_skin)
    res = subprocess.run([sys.executable, "-c", PROBE, str(tmp_path / "skin.npy")],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["started"] == [True, True, True]
    assert out["gone_reaped"] and out["gone_dir_removed"]
    assert "unknown sex 'robot'" in out["bad_error"]  # the error of the step run here
    n, shared, back = out["threads"]
    assert shared == max(1, n - 1) and back == n
    assert out["in_child"] and out["dir_removed"] and out["report_keys_same"]
    # one torch thread in the child, two here: the same skin but for rounding
    assert out["skin_diff_m"] < 1e-6 and out["posed_diff_m"] < 1e-6


def test_start_refuses_where_torch_is_loaded_or_the_child_is_off(template, posed_skin,
                                                                  monkeypatch):
    import torch

    from tailorme.app.pose_child import PoseStepChild

    torch.ones(4).sum()  # this test process has PyTorch, and its threads, already
    assert PoseStepChild.start(posed_skin, template, "female") is None
    monkeypatch.delitem(sys.modules, "torch")
    monkeypatch.setenv("TAILORME_POSE_CHILD", "0")
    assert PoseStepChild.start(posed_skin, template, "female") is None


def test_fit_of_a_posed_scan_with_and_without_the_child(tmp_path, template, posed_skin):
    scan = write_mesh(tmp_path / "posed.ply", posed_skin, template.skin_faces)
    docs = {}
    for name, env in (("child", {}), ("here", {"TAILORME_POSE_CHILD": "0"})):
        tmp = tmp_path / f"tmp-{name}"
        tmp.mkdir()
        res = run("fit", scan, "-o", tmp_path / name, "--json", tmp_path / f"{name}.json",
                  env={**env, "TMPDIR": str(tmp)})
        assert res.returncode == 0, res.stderr[-3000:]
        assert not list(tmp.iterdir())  # the child's folder removed
        docs[name] = json.loads((tmp_path / f"{name}.json").read_text())
    child, here = docs["child"]["pose"], docs["here"]["pose"]
    assert child["in_child_process"] and "in_child_process" not in here
    assert child["chosen"] == here["chosen"] == "standing"
    for k in ("keep", "standing"):
        assert abs(child["fit_error_outside_e_mm"][k] - here["fit_error_outside_e_mm"][k]) < 0.01
    assert docs["child"]["intersections"] == 0
