"""Benchmark: the REST service under load against a bare Starlette endpoint, same SQLite query.

GET a part's top-10 grasps (``/v1/parts/{id}/grasps?limit=10``) from 32 concurrent
keep-alive clients on loopback, for ``--seconds`` per round, alternating two servers started
here as subprocesses (uvicorn, one process each, access log off):

- ``app``: ``graspdb serve`` (service.app: validation, one read transaction, the part check,
  the count for paging, ETag);
- ``bare``: a Starlette route that runs only the grasp query on one read-only connection and
  returns the same bytes (the stored JSON records with grasp_id spliced in, as the app does);
- ``bare-json``: the same route decoding each record and encoding the list (json), the
  textbook way (the same server process as ``bare``, another path).

Reports requests/s, p50 and p99 latency per round and the median over rounds, and the ratio
app / bare; also each server's CPU time per request (from /proc), which is less sensitive to
other jobs on a shared machine than the throughput is. The database is synthetic (``--poses`` × ``--per-pose`` grasp records in the
stored form). With ``--pin`` (default on a machine with >= 2 cores) the server runs on core 0
and the load generator (asyncio, raw HTTP/1.1) on core 1.

    python bench/bench_service.py [--seconds 5] [--rounds 3] [--clients 32]
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as _dt
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PART = "bench-part"
SQL = (
    "SELECT g.id, g.record FROM grasps g JOIN parts p ON g.version_id = p.current_version WHERE p.id = ? "
    "ORDER BY g.pose, g.rank LIMIT ? OFFSET ?"
)  # fmt: skip  (Store.grasps' query)


def make_db(path: Path, poses: int, per_pose: int, seed: int = 0) -> None:
    """A database with one part of ``poses`` stable poses × ``per_pose`` synthetic grasps."""
    import numpy as np

    from db.store import Store

    rng = np.random.default_rng(seed)

    def v(n, s=0.05):
        return rng.normal(0, s, n).tolist()

    recs = []
    for k in range(poses):
        for _ in range(per_pose):
            recs.append({
                "stable_pose": k,
                "quality": {"margin_N": float(rng.uniform(1, 20)), "xi_N": float(rng.uniform(1, 40)), "sigma": v(3, 1), "resist_min_N": 50.0},
                "object_in_hand": {"position_m": v(3), "rotation": np.eye(3).tolist()},
                "gravity_hand_N": [0.0, 4.905, 0.0],
                "prismatic_m": [0.0, 0.001],
                "fingers": [{"contact_part_m": v(3), "normal_part": [0.0, 0.0, 1.0], "force_hand_N": v(3, 10), "joints": v(5, 0.5),
                             "torques_Nm": v(4, 2)} for _ in range(4)],  # fmt: skip
                "solver_status": "optimal",
            })  # fmt: skip
    rot = np.eye(3).tolist()
    with Store(path) as st:
        st.upsert_part(PART, "mesh", 0.5, 1.0)
        st.replace_part(
            PART, "bench", "paper-nakashima", {}, [{"rotation": rot, "probability": 1.0 / poses}] * poses, recs
        )


def bare_app(db: str):
    """The floor: one Starlette route, one read-only connection, the grasp query, JSON out."""
    import sqlite3

    from starlette.applications import Starlette
    from starlette.responses import Response
    from starlette.routing import Route

    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, isolation_level=None, check_same_thread=False)

    def query(request):
        limit = int(request.query_params.get("limit", 10))
        offset = int(request.query_params.get("offset", 0))
        return con.execute(SQL, (request.path_params["part_id"], limit, offset)).fetchall()

    async def grasps_raw(request):  # the same bytes as the app: the stored JSON, grasp_id spliced in
        body = "[" + ",".join(f'{{"grasp_id":{i},{r[1:]}' for i, r in query(request)) + "]"
        return Response(body.encode(), media_type="application/json")

    async def grasps_json(request):  # the textbook way: decode each record, encode the list
        recs = [dict(json.loads(r), grasp_id=i) for i, r in query(request)]
        return Response(json.dumps(recs, separators=(",", ":")).encode(), media_type="application/json")

    return Starlette(
        routes=[Route("/v1/parts/{part_id}/grasps", grasps_raw), Route("/json/v1/parts/{part_id}/grasps", grasps_json)]
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(kind: str, db: Path, core: int | None) -> tuple[subprocess.Popen, int]:
    port = _free_port()
    if kind == "app":
        cmd = [
            sys.executable,
            "-m",
            "graspdb",
            "serve",
            "--db",
            str(db),
            "--port",
            str(port),
            "--log-level",
            "warning",
            "--no-access-log",
        ]
    else:
        cmd = [sys.executable, __file__, "--serve-bare", str(db), "--port", str(port)]
    if core is not None:
        cmd = ["taskset", "-c", str(core)] + cmd
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    import urllib.error
    import urllib.request

    t0 = time.monotonic()
    while time.monotonic() - t0 < 600:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            if kind != "app":
                return proc, port
            # graspdb serve warms its plan path (the engine's programs) in the background and
            # answers /readyz 503 until then: timing before that measures the warm-up too
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=5) as r:
                    if r.status == 200:
                        return proc, port
            except urllib.error.HTTPError:
                pass
            time.sleep(0.5)
        except OSError:
            if proc.poll() is not None:
                raise RuntimeError(f"{kind} server failed: {proc.stderr.read().decode()[-1000:]}") from None
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError(f"{kind} server did not start (or /readyz stayed 503)")


async def _client(port: int, path: str, t_end: float, lat: list, errors: list) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    req = f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode()
    try:
        while True:
            t0 = time.perf_counter()
            if t0 >= t_end:
                break
            writer.write(req)
            head = await reader.readuntil(b"\r\n\r\n")
            status = int(head.split(b" ", 2)[1])
            n = 0
            for line in head.split(b"\r\n"):
                if line[:15].lower() == b"content-length:":
                    n = int(line[15:])
            await reader.readexactly(n)
            lat.append(time.perf_counter() - t0)
            if status != 200:
                errors.append(status)
    finally:
        writer.close()


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads), from /proc; nan elsewhere."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def load(port: int, path: str, clients: int, seconds: float, warmup: float = 1.0, pid: int | None = None) -> dict:
    """``clients`` concurrent keep-alive connections for ``seconds`` (after a warm-up)."""

    async def run(secs):
        lat, errors = [], []
        t_end = time.perf_counter() + secs
        t0 = time.perf_counter()
        await asyncio.gather(*[_client(port, path, t_end, lat, errors) for _ in range(clients)])
        return lat, errors, time.perf_counter() - t0

    asyncio.run(run(warmup))
    c0 = cpu_s(pid) if pid else float("nan")
    lat, errors, wall = asyncio.run(run(seconds))
    cpu = (cpu_s(pid) if pid else float("nan")) - c0
    lat.sort()
    q = lambda f: lat[min(len(lat) - 1, int(f * len(lat)))] * 1e3
    return {"requests": len(lat), "rps": len(lat) / wall, "p50_ms": q(0.50), "p99_ms": q(0.99), "errors": len(errors),
            "server_cpu_ms_per_req": cpu / max(1, len(lat)) * 1e3, "server_cpu_share": cpu / wall}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="measured seconds per round and server")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--limit", type=int, default=10)
    ap.add_argument("--poses", type=int, default=4)
    ap.add_argument("--per-pose", type=int, default=50)
    ap.add_argument(
        "--no-pin", dest="pin", action="store_false", help="do not pin the server and the load to separate cores"
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--serve-bare", metavar="DB", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve_bare:
        import uvicorn

        uvicorn.run(bare_app(args.serve_bare), host="127.0.0.1", port=args.port, log_level="warning", access_log=False)
        return 0

    pin = (
        args.pin
        and hasattr(os, "sched_setaffinity")
        and (os.cpu_count() or 1) >= 2
        and subprocess.run(["which", "taskset"], capture_output=True).returncode == 0
    )
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "bench.db"
        make_db(db, args.poses, args.per_pose)
        if pin:
            os.sched_setaffinity(0, {1})
        servers = {k: start_server(k, db, 0 if pin else None) for k in ("bare", "app")}
        path = f"/v1/parts/{PART}/grasps?limit={args.limit}"
        targets = {
            "bare": (servers["bare"], path),
            "bare-json": (servers["bare"], "/json" + path),
            "app": (servers["app"], path),
        }
        rounds = {k: [] for k in targets}
        try:
            for r in range(args.rounds):
                for k in list(targets) if r % 2 == 0 else list(targets)[::-1]:
                    (proc, port), p = targets[k]
                    res = load(port, p, args.clients, args.seconds, pid=proc.pid)
                    rounds[k].append(res)
                    if not args.json:
                        print(f"round {r + 1} {k:9s}: {res['rps']:8.0f} req/s  p50 {res['p50_ms']:6.2f} ms  p99 {res['p99_ms']:6.2f} ms  "
                              f"server CPU {res['server_cpu_ms_per_req']:.3f} ms/req ({res['server_cpu_share']:.0%} of a core)  "
                              f"({res['requests']} requests, {res['errors']} errors)", flush=True)  # fmt: skip
        finally:
            for proc, _ in servers.values():
                proc.terminate()
                proc.wait(timeout=20)
    med = {
        k: {m: statistics.median(x[m] for x in v) for m in ("rps", "p50_ms", "p99_ms", "server_cpu_ms_per_req")}
        for k, v in rounds.items()
    }
    ratios = [a["rps"] / b["rps"] for a, b in zip(rounds["app"], rounds["bare"])]
    out = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
                   f"Python {platform.python_version()}",  # fmt: skip
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="minutes"),
        "load_avg": os.getloadavg(),
        "pinned": pin, "clients": args.clients, "limit": args.limit, "seconds": args.seconds,
        "rounds": rounds, "median": med, "ratio_rps_per_round": ratios, "ratio_rps_median": statistics.median(ratios),
        "ratio_rps_json_median": statistics.median(a["rps"] / b["rps"] for a, b in zip(rounds["app"], rounds["bare-json"])),
        "ratio_cpu": med["bare"]["server_cpu_ms_per_req"] / med["app"]["server_cpu_ms_per_req"],
        "ratio_cpu_json": med["bare-json"]["server_cpu_ms_per_req"] / med["app"]["server_cpu_ms_per_req"],
    }  # fmt: skip
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, m in med.items():
            print(
                f"median {k:9s}: {m['rps']:6.0f} req/s  p50 {m['p50_ms']:6.2f} ms  p99 {m['p99_ms']:6.2f} ms  server CPU {m['server_cpu_ms_per_req']:.3f} ms/req"
            )
        print(
            f"ratio app/bare (req/s): {out['ratio_rps_median']:.2f} (per round {', '.join(f'{x:.2f}' for x in ratios)}); "
            f"app/bare-json {out['ratio_rps_json_median']:.2f}"
        )
        print(f"capacity ratio from server CPU per request: app/bare {out['ratio_cpu']:.2f}, app/bare-json {out['ratio_cpu_json']:.2f}; "
              f"load average {', '.join(f'{x:.1f}' for x in out['load_avg'])}; pinned {pin}")  # fmt: skip
    errs = sum(x["errors"] for v in rounds.values() for x in v)
    return 1 if errs else 0


if __name__ == "__main__":
    sys.exit(main())
