"""graspdb.cli: the ``graspdb`` command line (in-process through ``main(argv)``, and once as the
installed console script).

Contracts (docs/contracts.md, "Command line"): ``example3 --json`` has the keys {"paper", "ours": {"initial",
"optimized", "optimized_extended", "optimized_motor_limits"}, "choices"}; bad input ends with exit code 2 and a one-line message, never a
traceback; an unknown subcommand is argparse's exit code 2.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from graspdb.cli import main
from pipeline.examples import example3_forces

ROOT = Path(__file__).resolve().parent.parent
INITIAL_KEYS = {"xi_N", "q_s_m", "p_m_xz_m", "dmin_sigma_N"}


@pytest.fixture(autouse=True)
def _cache_env(monkeypatch):
    # main() (re)points JAX's compilation cache at $GRASPDB_JAX_CACHE: keep it on the tests' cache.
    monkeypatch.setenv("GRASPDB_JAX_CACHE", os.environ.get("GRASPDB_JAX_CACHE") or str(ROOT / ".jax_cache"))


@pytest.fixture(scope="module")
def xi_ours() -> float:
    return example3_forces()["ours"]["xi_N"]


def _run(capsys, argv):
    try:
        rc = main(argv)
    except Exception as exc:  # the CLI must turn bad input into exit 2, not raise
        pytest.fail(f"main({argv}) raised {type(exc).__name__}: {exc}")
    out, err = capsys.readouterr()
    return rc, out, err


def _check_report(rep: dict, xi_ours: float) -> None:
    assert {"paper", "ours", "choices"} <= set(rep)
    assert {"initial", "optimized"} <= set(rep["ours"])
    init = rep["ours"]["initial"]
    assert INITIAL_KEYS <= set(init)
    opt = rep["ours"]["optimized"]
    assert opt is not None
    assert INITIAL_KEYS <= set(opt)
    assert opt["inside_object_area"] is True
    assert opt["xi_N"] > init["xi_N"]  # the synthesis raised ξ (the figures are in bench/README.md)
    assert opt["dmin_sigma_ratio"] <= 1.5
    assert min(opt["dmin_sigma_N"]) == pytest.approx(opt["xi_N"], rel=1e-12)
    assert rep["paper"]["optimized"]["xi_N"] == 22
    lit = rep["ours"]["optimized_motor_limits"]  # the sensitivity case: motor torques as joint limits
    xi0_lit = rep["sensitivity"]["motor torques as joint limits"]["xi_N"]
    assert lit["xi_gain"] == pytest.approx(lit["xi_N"] / xi0_lit, rel=1e-12)
    assert lit["xi_gain"] > 1.5 and lit["inside_object_area"] is True  # measured 2.23x (bench/README.md)
    assert init["xi_N"] == pytest.approx(xi_ours, rel=1e-12)
    assert len(init["q_s_m"]) == 2 and len(init["p_m_xz_m"]) == 2 and len(init["dmin_sigma_N"]) == 3
    assert min(init["dmin_sigma_N"]) == pytest.approx(init["xi_N"], rel=1e-12)
    assert rep["paper"]["xi_N"] == 7.1
    assert isinstance(rep["choices"], dict) and rep["choices"]


def test_example3_json(capsys, xi_ours):
    rc, out, err = _run(capsys, ["example3", "--json"])
    assert rc == 0, err
    _check_report(json.loads(out), xi_ours)


def test_example3_text(capsys, xi_ours):
    rc, out, err = _run(capsys, ["example3"])
    assert rc == 0, err
    assert "7.10" in out and "22.00" in out
    assert f"{xi_ours:.2f}" in out
    assert "Example 3 optimized" in out
    assert "Traceback" not in out + err


def test_demo(capsys, xi_ours, tmp_path):
    rc, out, err = _run(capsys, ["demo", "--out", str(tmp_path)])
    assert rc == 0, err
    assert "xi" in out
    assert f"{xi_ours:.2f}" in out
    from db.store import Store

    with Store(tmp_path / "grasps.db", readonly=True) as st:
        parts = st.parts()
    assert {p["id"] for p in parts} == {
        "mirror-shell",
        "l-bracket",
        "flanged-sleeve",
        "housing-box",
        "housing-box-scan",
    }
    assert all(p["status"] == "ok" and p["grasps"] > 0 for p in parts)
    # every stable pose of the meshes (issue 16): the mirror shell's 0.8 % poses are below the threshold
    assert all(p["covered_probability"] >= 0.99 for p in parts if p["source"] == "mesh")
    from pipeline.samples import SCAN_POSE

    (scan,) = [p for p in parts if p["source"] == "capture"]  # the rendered multi-view capture
    assert np.linalg.norm(np.asarray(scan["part_in_world"])[:3, 3] - SCAN_POSE[:3, 3]) < 0.005


def test_bad_K_is_one_line_exit_2(capsys):
    rc, out, err = _run(capsys, ["example3", "--K", "2"])
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "K" in lines[0]
    assert "Traceback" not in out + err


@pytest.mark.parametrize(
    "argv", [["no-such-command"], [], ["example3", "--mode", "bogus"], ["example3", "--K", "eight"]]
)
def test_argparse_errors_exit_2(capsys, argv):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    out, err = capsys.readouterr()
    assert "usage:" in err and "Traceback" not in out + err


def test_console_script(xi_ours):
    # The installed entry point, its JSON alone on stdout; without the synthesis, which the
    # in-process tests above run (a second process would only trace and run it again).
    script = Path(sys.executable).parent / "graspdb"
    assert script.exists(), f"{script} missing: install the package (bash install.sh)"
    proc = subprocess.run(
        [str(script), "example3", "--json", "--no-optimize"], capture_output=True, text=True, timeout=300, cwd=ROOT,
        env=dict(os.environ),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    rep = json.loads(proc.stdout)
    assert {"paper", "ours", "choices", "sensitivity"} <= set(rep)
    init = rep["ours"]["initial"]
    assert INITIAL_KEYS <= set(init)
    assert init["xi_N"] == pytest.approx(xi_ours, rel=1e-12)
    assert min(init["dmin_sigma_N"]) == pytest.approx(init["xi_N"], rel=1e-12)
    assert rep["ours"]["optimized"] is None and rep["paper"]["optimized"]["xi_N"] == 22
