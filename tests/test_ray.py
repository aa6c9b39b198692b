"""The Ray executor (issue 15) on a real local Ray cluster on loopback.

One cluster for the module: a head (``ray start --head``) and a second node (``ray start
--address``), each its own process group with one CPU, on loopback, no dashboard, no usage
statistics, token authentication with a token made here. The nodes' address is 127.0.0.2: Ray
replaces 127.0.0.1 and localhost by the machine's network address, any other 127/8 address
(loopback on Linux) it keeps. (Ray's servers still listen on every interface: Ray has no option
for that; the token guards them.) The tests:

- the catalog through the cluster gives the same stored grasps as the local executor: the
  same inputs hashes, the same poses and ranks, ξ and V* equal to 1e-9, contacts to 1e-12 m;
- a worker process is killed (SIGKILL) while it computes a part: Ray retries the task, the
  run completes, every part is stored exactly once (one version, one grasp set), the grasps
  are again the local executor's; a rerun through the cluster skips every part.

Every process the fixture starts is ended at teardown (by process id: the ``ray start``
processes and all their descendants).
"""

from __future__ import annotations

import io
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

ray = pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")

from db.store import Store  # noqa: E402
from pipeline.precompute import PrecomputeOptions, precompute  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
OPT = PrecomputeOptions(max_poses=1, yaws=(0.0,), n_candidates=800)  # the shapes of test_precompute
PARTS = {"part-a": (100.0, 60.0, 150.0), "part-b": (110.0, 70.0, 140.0)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.2", 0))
        return s.getsockname()[1]


def _ray_cli() -> str:
    return str(Path(sys.executable).with_name("ray"))


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    import jax

    tmp = Path(tempfile.mkdtemp(prefix="gray-", dir="/tmp"))  # short: Ray's unix sockets live under it
    token = tmp / "auth_token"
    token.write_text(secrets.token_hex(32))
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_TOKEN_PATH=str(token), PYTHONUNBUFFERED="1",
               GRASPDB_JAX_CACHE=str(jax.config.jax_compilation_cache_dir),
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))  # fmt: skip
    port = _free_port()
    address = f"127.0.0.2:{port}"
    common = ["--node-ip-address", "127.0.0.2", "--num-cpus", "1", "--disable-usage-stats", "--block"]
    procs = []
    saved = {k: os.environ.get(k) for k in ("RAY_AUTH_TOKEN_PATH", "RAY_USAGE_STATS_ENABLED")}
    os.environ.update(RAY_AUTH_TOKEN_PATH=str(token), RAY_USAGE_STATS_ENABLED="0")  # the driver: this process
    try:
        head = [_ray_cli(), "start", "--head", "--port", str(port), "--include-dashboard", "false",
                "--temp-dir", str(tmp / "ray"), *common]  # fmt: skip
        procs.append(subprocess.Popen(head, env=env, start_new_session=True, stdout=open(tmp / "head.log", "wb"),
                                      stderr=subprocess.STDOUT))  # fmt: skip
        _wait_nodes(address, 1, procs, tmp)
        node = [_ray_cli(), "start", "--address", address, *common]
        procs.append(subprocess.Popen(node, env=env, start_new_session=True, stdout=open(tmp / "node.log", "wb"),
                                      stderr=subprocess.STDOUT))  # fmt: skip
        _wait_nodes(address, 2, procs, tmp)
        yield {"address": address, "procs": procs, "tmp": tmp}
    finally:
        _stop(procs)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        shutil.rmtree(tmp, ignore_errors=True)


def _wait_nodes(address: str, n: int, procs, tmp: Path, timeout_s: float = 180.0) -> None:
    t0 = time.monotonic()
    while True:
        for p in procs:
            if p.poll() is not None:
                logs = "".join(f.read_text()[-3000:] for f in tmp.glob("*.log"))
                raise RuntimeError(f"ray start exited ({p.returncode}): {logs}")
        try:
            ray.init(address=address, logging_level="warning", log_to_driver=False)
            try:
                alive = sum(1 for x in ray.nodes() if x["Alive"])
            finally:
                ray.shutdown()
            if alive >= n:
                return
        except (ConnectionError, RuntimeError):
            pass
        if time.monotonic() - t0 > timeout_s:
            raise RuntimeError(f"the Ray cluster did not come up with {n} nodes in {timeout_s:.0f} s")
        time.sleep(1.0)


#: Seconds the ``ray start`` processes get after SIGTERM before SIGKILL. Short: Ray's daemons
#: (gcs_server, raylet) outlive SIGTERM for longer than a teardown should wait.
TERM_GRACE_S = 3.0


def _stop(procs) -> None:
    """End the ``ray start`` processes and every descendant, by pid: SIGTERM, then SIGKILL."""
    tree = []
    for p in procs:
        try:
            tree += [psutil.Process(p.pid), *psutil.Process(p.pid).children(recursive=True)]
        except psutil.NoSuchProcess:
            pass
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for q in tree:
            try:
                q.send_signal(sig)
            except psutil.NoSuchProcess:
                pass
        _, alive = psutil.wait_procs(tree, timeout=TERM_GRACE_S if sig == signal.SIGTERM else 15)
        if not alive:
            break
        tree = alive
    for p in procs:
        p.wait(timeout=30)


@pytest.fixture(scope="module")
def catalog(tmp_path_factory):
    d = tmp_path_factory.mktemp("raycat")
    lines = []
    for i, (pid, dims) in enumerate(PARTS.items()):
        trimesh.creation.box(dims).export(d / f"{pid}.stl")
        lines.append(f"  - {{id: {pid}, mesh: {pid}.stl, unit: mm, mass_kg: {0.5 + 0.1 * i}, friction: 1.0}}")
    (d / "catalog.yaml").write_text("parts:\n" + "\n".join(lines) + "\n")
    out = io.StringIO()
    summary = precompute(d / "catalog.yaml", d / "local.db", OPT, out=out)  # the local executor: the reference
    assert summary["failed"] == 0, out.getvalue()
    return d


def _stored(db) -> dict:
    with Store(db) as st:
        hashes = dict(st.con.execute("SELECT part_id, inputs_hash FROM part_versions").fetchall())
        n_versions = st.con.execute("SELECT COUNT(*) FROM part_versions").fetchone()[0]
        assert st.integrity_check() == "ok"
        return {"hashes": hashes, "versions": n_versions, "parts": {p: st.grasps(p) for p in PARTS},
                "poses": {p: st.stable_poses(p) for p in PARTS}}  # fmt: skip


def _assert_same(got: dict, ref: dict) -> None:
    assert got["hashes"] == ref["hashes"] and set(got["hashes"]) == set(PARTS)
    assert got["versions"] == len(PARTS)  # every part stored exactly once
    for p in PARTS:
        a, b = got["parts"][p], ref["parts"][p]
        assert a and len(a) == len(b)
        np.testing.assert_allclose(
            [x["rotation"] for x in got["poses"][p]], [x["rotation"] for x in ref["poses"][p]], atol=1e-12
        )
        for x, y in zip(a, b):
            assert (x["stable_pose"], x["rank"], x["inputs_hash"]) == (y["stable_pose"], y["rank"], y["inputs_hash"])
            for q in ("xi_N", "margin_N"):
                assert x["quality"][q] == pytest.approx(y["quality"][q], rel=1e-9, abs=1e-9)
            cx = [f["contact_part_m"] for f in x["fingers"]]
            np.testing.assert_allclose(cx, [f["contact_part_m"] for f in y["fingers"]], atol=1e-12)


def test_ray_cluster_stores_the_local_executors_grasps(cluster, catalog):
    out = io.StringIO()
    summary = precompute(catalog / "catalog.yaml", catalog / "ray.db", OPT, out=out, executor="ray",
                         address=cluster["address"])  # fmt: skip
    log = out.getvalue()
    assert summary["failed"] == 0, log
    assert sorted(r["part"] for r in summary["parts"] if r["status"] == "ok") == sorted(PARTS)
    assert f"{len(PARTS)}/{len(PARTS)} parts" in log and "done in" in log  # progress as parts finish
    _assert_same(_stored(catalog / "ray.db"), _stored(catalog / "local.db"))


def _task_workers(procs) -> list:
    """The Ray worker processes that execute one of our part tasks now (their title names it)."""
    out = []
    for p in procs:
        try:
            kids = psutil.Process(p.pid).children(recursive=True)
        except psutil.NoSuchProcess:
            continue
        for q in kids:
            try:
                cmd = " ".join(q.cmdline())
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            if cmd.startswith("ray::") and "_ray_part" in cmd:
                out.append(q)
    return out


def test_a_killed_worker_is_retried_and_a_rerun_skips_everything(cluster, catalog):
    killed = []
    stop = threading.Event()

    def killer():  # kill the first worker seen computing a part, once
        while not stop.is_set() and not killed:
            for q in _task_workers(cluster["procs"]):
                time.sleep(2.0)  # well inside the part's computation
                try:
                    if "_ray_part" not in " ".join(q.cmdline()):  # done meanwhile: idle now
                        continue
                    q.kill()
                    killed.append(q.pid)
                except psutil.NoSuchProcess:
                    continue
                break
            time.sleep(0.2)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    out = io.StringIO()
    try:
        summary = precompute(catalog / "catalog.yaml", catalog / "kill.db", OPT, out=out, executor="ray",
                             address=cluster["address"])  # fmt: skip
    finally:
        stop.set()
        t.join(timeout=10)
    assert killed, "no worker was seen computing a part"
    assert summary["failed"] == 0, out.getvalue()
    got = _stored(catalog / "kill.db")
    _assert_same(got, _stored(catalog / "local.db"))  # stored once each, and the same grasps
    out = io.StringIO()
    summary = precompute(catalog / "catalog.yaml", catalog / "kill.db", OPT, out=out, executor="ray",
                         address=cluster["address"])  # fmt: skip
    assert summary["failed"] == 0
    assert [r["status"] for r in summary["parts"]] == ["skipped (unchanged)"] * len(PARTS)
    assert all(f"{p}: unchanged, skipped" in out.getvalue() for p in PARTS)
    assert _stored(catalog / "kill.db") == got


def test_cancelling_a_ray_run_ends_its_ray_job(cluster, catalog, tmp_path):
    """What POST /v1/runs/{id}/cancel does to a run with executor ray (service.app._stop on the
    driver's process group): the driver ends, and with it the Ray job: the workers computing its
    parts stop; nothing is stored."""
    from service.app import _stop as stop_run

    db = tmp_path / "g.db"
    cmd = [sys.executable, "-m", "pipeline.precompute", str(catalog / "catalog.yaml"), "--db", str(db),
           "--max-poses", "1", "--candidates", "800", "--executor", "ray", "--address", cluster["address"]]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        t0 = time.monotonic()
        while not _task_workers(cluster["procs"]):
            assert proc.poll() is None and time.monotonic() - t0 < 300
            time.sleep(0.2)
        stop_run(proc)
        assert proc.poll() is not None
        t0 = time.monotonic()
        while _task_workers(cluster["procs"]):  # Ray ends the job's workers once its driver is gone
            assert time.monotonic() - t0 < 60, "the Ray job's tasks outlived its driver"
            time.sleep(0.5)
    finally:
        if proc.poll() is None:
            proc.kill()
    with Store(db) as st:
        assert st.integrity_check() == "ok"
        assert st.con.execute("SELECT COUNT(*) FROM part_versions").fetchone()[0] == 0
