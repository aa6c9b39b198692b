"""The REST service (v1) for the cell: parts, ranked grasps, pick plans and precompute runs.

The cell needs, per part it picks, a grasp it can trust while the nightly batch may be
rewriting the same database; this app serves the store's current state consistently and fast.
Build the app with :func:`create_app` and run it with uvicorn (``graspdb serve --db PATH``).
The endpoints and formats are the contract of docs/contracts.md, "REST API (v1)".

- **Reads** go through read-only SQLite connections (one per worker thread) on a WAL
  database, so a precompute writing the same file never blocks them; every request reads in
  **one** read transaction (:meth:`db.store.Store.snapshot`), so a response is one consistent
  state of the database: a part's whole old grasp set or its whole new one.
- **Mutations** (``POST /v1/runs``, ``POST /v1/runs/{id}/cancel`` or ``DELETE /v1/runs/{id}``)
  need ``Authorization: Bearer <token>``; the token comes
  from ``$GRASPDB_TOKEN`` or a token file. 401 without a token, 403 with a wrong one (or when
  the server has none configured: mutations are then disabled).
- Request bodies are limited (``max_body_bytes``, 413 beyond).
- A run (``POST /v1/runs``) is the batch in a subprocess, ``python -m pipeline.precompute
  CATALOG --db PATH --run-id N``, whose output goes to ``<db>.run-<N>.log`` beside the
  database; it reports its progress into the ``runs`` row, and a run that dies before it
  finishes is marked failed when the subprocess ends. ``GET /v1/runs`` lists the runs; a
  cancel ends the subprocess's process group (and so the Ray job of an ``executor: ray`` run)
  and marks the run cancelled.
- Grasp lists are paged (``limit``, ``offset``; ``X-Total-Count``, ``Link: rel="next"``) and
  carry an ``ETag`` (a hash of the body) with ``Cache-Control: no-cache``; a matching
  ``If-None-Match`` gets 304.
- The grasp list is the cell's hot path: its plain, valid requests are served by
  :class:`FastGraspsRoute` ahead of FastAPI's router (same responses; everything else, and the
  published schema, is the FastAPI route's).
- Errors are ``{"detail": "<field>: <what is wrong>", "field": "<field>"}`` with 401/403,
  404 (unknown id), 409 (the part has no grasps yet, or the run to cancel is not running), 413, 422 (invalid input) or 503 (the
  database cannot be read); never a traceback. A run request's catalog must lie inside the
  server's ``--catalog-root`` (422 otherwise).

Frames of a plan: see :mod:`service.plan` (eq. (51); the arm base's +Z is taken as up).
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import logging
import os
import sqlite3
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from fastapi import Depends, FastAPI, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Match, NoMatchFound, compile_path, get_route_path

import pipeline
from db.store import SCHEMA_VERSION, Store, StoreError
from service import models
from service.plan import (
    RECHECK_TOP,
    SCENE_MARGIN_M,
    TILT_TOL_DEG,
    PlanError,
    check_rotation,
    first_free,
    match_stable_pose,
    plan_grasp,
    recheck,
)

log = logging.getLogger("graspdb.service")

#: The folder holding the ``pipeline`` package this server imports: a run's subprocess starts
#: there with it first on PYTHONPATH, so that it runs the same code as the server (installed or not).
REPO_ROOT = Path(pipeline.__file__).resolve().parent.parent
#: Default request body limit [bytes]: a plan or run request is well under 1 KiB.
MAX_BODY_BYTES = 64 * 1024
#: Default smallest ICP fitness accepted for a capture's localization.
MIN_FITNESS = 0.8
MAX_ID = 2**62
#: The stereo pipeline at pick time (pipeline.capture.CaptureOptions): views matched at half
#: resolution over the depths a low-resolution pass finds, no per-view normals (the prior
#: registration needs only the model's), the floor found and dropped first. The batch keeps
#: the full-resolution defaults (its contact normals come from the cloud).
PICK_CAPTURE_ARGS = {"match_scale": 0.5, "auto_disparity": True, "view_normals": False, "floor_first": True}
#: Default smallest share of the localized model's upward faces that the capture must show.
MIN_COVERAGE = 0.5
#: Threads that compute plans (their own pool, warmed at start-up).
PLAN_THREADS = 2
#: Busy timeout of the read connections [s].
READ_BUSY_TIMEOUT_S = 2.0
#: Bounds of GET /v1/parts/{part_id}/grasps' parameters, shared by its FastAPI declaration (the
#: published schema, the validation) and :class:`FastGraspsRoute` (which takes only values inside).
PART_ID_MAX_LEN = 200
POSE_MAX = 1_000_000
LIMIT_DEFAULT, LIMIT_MAX = 20, 500
OFFSET_MAX = 1_000_000_000
_GRASPS_QUERY_BOUNDS = {b"stable_pose": (0, POSE_MAX), b"limit": (1, LIMIT_MAX), b"offset": (0, OFFSET_MAX)}

_ERR = {"model": models.Error}


class ApiError(Exception):
    """An error response: status, message (naming the field) and the field."""

    def __init__(self, status: int, detail: str, field: str | None = None, headers: dict | None = None, **extra):
        super().__init__(detail)
        self.status, self.detail, self.field, self.headers, self.extra = status, detail, field, headers, extra


def _error(status: int, detail: str, field: str | None = None, headers=None, **extra) -> JSONResponse:
    return JSONResponse({"detail": detail, "field": field, **extra}, status_code=status, headers=headers)


def _loc(loc) -> str:
    """A pydantic error location as a dotted path without its source: ("body", "a", 0) → "a[0]"."""
    parts = list(loc)
    if parts and parts[0] in ("body", "query", "path", "header", "cookie"):
        parts = parts[1:]
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "body"


class BodyLimit:
    """ASGI middleware: refuse request bodies over ``limit`` bytes with 413 (Content-Length or
    streamed), before the app reads them."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, int(limit)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            return await self.app(scope, receive, send)
        too_big = _error(413, f"body: larger than the limit of {self.limit} bytes", "body")
        for k, v in scope.get("headers", ()):
            if k == b"content-length":
                try:
                    n = int(v)
                except ValueError:
                    return await _error(400, "content-length: not an integer", "content-length")(scope, receive, send)
                if n > self.limit:
                    return await too_big(scope, receive, send)
        body, more = bytearray(), True
        while more:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            body += msg.get("body", b"")
            more = msg.get("more_body", False)
            if len(body) > self.limit:
                return await too_big(scope, receive, send)
        done = False

        async def replay():
            nonlocal done
            if not done:
                done = True
                return {"type": "http.request", "body": bytes(body), "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)


def fast_grasps_args(part_id: str, query: bytes) -> tuple[str, int | None, int, int] | None:
    """(part_id, stable_pose, limit, offset) of a grasp-list request in the plain form that
    :class:`FastGraspsRoute` serves: a part id of at most PART_ID_MAX_LEN characters and a query
    of nothing but ``stable_pose``, ``limit`` and ``offset``, each at most once, as decimal
    digits within their bounds. None for anything else (invalid, unknown or repeated
    parameters, escapes, signs, blanks): that is FastAPI's route's to validate and answer."""
    if len(part_id) > PART_ID_MAX_LEN:
        return None
    vals: dict[bytes, int] = {}
    if query:
        for pair in query.split(b"&"):
            key, eq, v = pair.partition(b"=")
            bounds = _GRASPS_QUERY_BOUNDS.get(key)
            if bounds is None or not eq or key in vals or not (0 < len(v) <= 10 and v.isdigit()):
                return None
            n = int(v)
            if not bounds[0] <= n <= bounds[1]:
                return None
            vals[key] = n
    return part_id, vals.get(b"stable_pose"), vals.get(b"limit", LIMIT_DEFAULT), vals.get(b"offset", 0)


class FastGraspsRoute(BaseRoute):
    """``GET /v1/parts/{part_id}/grasps`` for plain, valid queries, ahead of FastAPI's routes.

    Why it bypasses FastAPI: this is the cell's hot path, and FastAPI's per-request routing,
    dependency and parameter handling are a large share of a request's server time (measured
    in bench/README.md, "The REST service"). This route takes only the requests that
    :func:`fast_grasps_args` accepts and answers them with ``respond`` (the same function the
    FastAPI route calls); every other request (HEAD, a parameter out of bounds, malformed or
    unknown) falls through to the FastAPI route declared for the same path, which validates it
    (422), answers it, and is what the OpenAPI schema publishes. Errors raised by ``respond``
    (404, 409, database) go through the app's exception handlers like any route's.
    """

    def __init__(self, path: str, respond):
        self.path, self.respond = path, respond
        self.path_regex, self.path_format, self.param_convertors = compile_path(path)

    def matches(self, scope):
        if scope["type"] != "http" or scope["method"] != "GET":
            return Match.NONE, {}
        m = self.path_regex.match(get_route_path(scope))
        args = m and fast_grasps_args(m["part_id"], scope.get("query_string", b""))
        if not args:
            return Match.NONE, {}
        return Match.FULL, {"path_params": {"part_id": args[0]}, "graspdb.grasps_args": args}

    def url_path_for(self, name, /, **path_params):
        raise NoMatchFound(name, path_params)

    async def handle(self, scope, receive, send):
        if_none_match = None
        for k, v in scope["headers"]:
            if k == b"if-none-match":
                if_none_match = v.decode("latin-1")
                break
        await self.respond(*scope["graspdb.grasps_args"], if_none_match)(scope, receive, send)


def _etag_matches(header: str | None, etag: str) -> bool:
    if not header:
        return False
    tags = [t.strip() for t in header.split(",")]
    return "*" in tags or any(t.removeprefix("W/") == etag for t in tags)


def create_app(db_path, *, token: str | None = None, capture_root=None, max_body_bytes: int = MAX_BODY_BYTES,
               tilt_tol_deg: float = TILT_TOL_DEG, min_fitness: float = MIN_FITNESS, catalog_root=None,
               ray_address: str | None = None, scene_margin_m: float = SCENE_MARGIN_M, hand=None,
               warm: bool = False, min_coverage: float = MIN_COVERAGE) -> FastAPI:  # fmt: skip
    """The FastAPI app over the grasp database ``db_path`` (which must exist: StoreError otherwise).

    token : the bearer token for mutations (None: mutations are refused with 403)
    capture_root : folder under which plan requests may name stereo capture folders (None: off)
    max_body_bytes : request body limit; tilt_tol_deg : stable-pose match tolerance [deg];
    min_fitness : the smallest localization fitness accepted for a capture plan; min_coverage : the
    smallest share of the localized model's upward faces that the capture shows (service.localize.coverage).
    catalog_root : folder that run requests' catalogs must lie in (None: any file the server can read)
    ray_address : the Ray cluster of runs with ``executor: ray`` (None: a local Ray instance per run)
    scene_margin_m : the smallest clearance of a capture plan's hand to the captured scene [m];
    hand : the hand model of the stored grasps (default: the paper's hand).
    warm : at start-up, warm the plan path in a thread (``graspdb serve`` does); /readyz answers
    503 until it is done, so that the first plan is as fast as the next ones.
    """
    db_path = Path(db_path)
    with Store(db_path, readonly=True) as st:  # fails clearly for a missing or foreign file
        mode = st.con.execute("PRAGMA journal_mode").fetchone()[0]
    if mode.lower() != "wal":  # readers must never wait on a writer: WAL is a property of the file
        try:
            con = sqlite3.connect(db_path)
            try:
                con.execute("PRAGMA journal_mode = WAL")
            finally:
                con.close()
        except sqlite3.Error as exc:
            raise StoreError(
                f"{db_path}: cannot switch the database to WAL mode ({exc}); readers would wait on writers"
            ) from None
    root = None if capture_root is None else Path(capture_root).resolve()
    cat_root = None if catalog_root is None else Path(catalog_root).resolve()
    local = threading.local()
    hands = {}

    def the_hand():
        if "h" not in hands:
            import jaxgrasp as jg

            hands["h"] = jg.paper_hand() if hand is None else hand
        return hands["h"]

    def store() -> Store:
        st = getattr(local, "store", None)
        if st is None:
            # readers never wait on a writer in WAL; the short busy timeout bounds the rare
            # waits (WAL recovery, the last connection's checkpoint) on the event loop's thread
            st = local.store = Store(db_path, readonly=True, timeout_s=READ_BUSY_TIMEOUT_S)
        return st

    app = FastAPI(
        title="graspdb",
        version="1",
        description="Ranked grasps of a four-fingered hand per part type and stable pose, and pick plans (Nakashima et al., "
        "eq. (51)). SI units: m, N, N·m, rad. Poses map `from` to `to` as x_to = rotation · x_from + position_m.",
    )
    app.add_middleware(BodyLimit, limit=max_body_bytes)
    app.state.db_path = db_path
    bearer = HTTPBearer(auto_error=False, description="the server's token ($GRASPDB_TOKEN or --token-file)")

    # ------------------------------------------------------------------ errors

    @app.exception_handler(ApiError)
    async def _api_error(request, exc: ApiError):
        return _error(exc.status, exc.detail, exc.field, exc.headers, **exc.extra)

    @app.exception_handler(PlanError)
    async def _plan_error(request, exc: PlanError):
        return _error(exc.status, str(exc), exc.field)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request, exc: RequestValidationError):
        errs = exc.errors()
        e = errs[0] if errs else {"loc": ("body",), "msg": "invalid"}
        field = "body" if e.get("type") == "json_invalid" else _loc(e.get("loc", ("body",)))
        more = f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""
        return _error(422, f"{field}: {e.get('msg', 'invalid')}{more}", field)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request, exc: StarletteHTTPException):
        return _error(exc.status_code, str(exc.detail), None, getattr(exc, "headers", None))

    @app.exception_handler(sqlite3.Error)
    async def _db_error(request, exc: sqlite3.Error):
        log.warning("database error: %s", exc)
        return _error(503, f"database: {exc}", None, {"Retry-After": "1"})

    @app.exception_handler(StoreError)
    async def _store_error(request, exc: StoreError):
        return _error(503, f"database: {exc}", None, {"Retry-After": "1"})

    def require_token(cred: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:
        if cred is None or not cred.credentials:
            raise ApiError(
                401, "authorization: a bearer token is required", "authorization", {"WWW-Authenticate": "Bearer"}
            )
        if token is None:
            raise ApiError(
                403, "authorization: mutations are disabled (the server has no token configured)", "authorization"
            )
        if not hmac.compare_digest(cred.credentials.encode(), token.encode()):
            raise ApiError(403, "authorization: wrong token", "authorization")

    def part_or_404(st: Store, part_id: str) -> dict:
        p = st.part(part_id)
        if p is None:
            raise ApiError(404, f"part_id: unknown part {part_id!r}", "part_id")
        return p

    # ------------------------------------------------------------------ health

    @app.get("/healthz", response_model=models.Health, tags=["health"])
    def healthz():
        """The process is up."""
        return {"status": "ok"}

    @app.get("/readyz", response_model=models.Ready, responses={503: _ERR}, tags=["health"])
    def readyz():
        """The database can be read and the plan path is warm (503 while it compiles)."""
        if not ready["done"]:
            raise ApiError(503, "readyz: warming up (compiling and loading the plan path)", None, {"Retry-After": "1"})
        with store().snapshot() as st:
            n = st.con.execute("SELECT COUNT(*) FROM parts").fetchone()[0]
        return {"status": "ready", "parts": n, "schema_version": SCHEMA_VERSION}

    # ------------------------------------------------------------------ parts and grasps

    @app.get("/v1/parts", response_model=list[models.Part], responses={503: _ERR}, tags=["parts"])
    def parts():
        """Every part type, by id."""
        with store().snapshot() as st:
            return st.parts()

    @app.get("/v1/parts/{part_id}", response_model=models.PartDetail, responses={404: _ERR, 503: _ERR}, tags=["parts"])
    def part(part_id: str = PathParam(max_length=200)):
        """One part type with its stable poses."""
        with store().snapshot() as st:
            p = part_or_404(st, part_id)
            return dict(p, poses=st.stable_poses(part_id))

    list_headers = {
        "ETag": {"description": "hash of the body; send it back in If-None-Match", "schema": {"type": "string"}},
        "Cache-Control": {"description": "no-cache: revalidate with the ETag", "schema": {"type": "string"}},
        "X-Total-Count": {"description": "grasps matching the query (all pages)", "schema": {"type": "integer"}},
        "Link": {"description": 'the next page, rel="next", when there is one', "schema": {"type": "string"}},
    }

    def grasps_response(
        part_id: str, stable_pose: int | None, limit: int, offset: int, if_none_match: str | None
    ) -> Response:
        """One page of a part's grasps: the response of both routes of the grasp list."""
        with store().snapshot() as st:
            page = st.grasp_page(part_id, stable_pose, limit, offset, raw=True)
        if page is None:
            raise ApiError(404, f"part_id: unknown part {part_id!r}", "part_id")
        if page["grasps_all"] == 0:
            raise ApiError(409, f"part_id: part {part_id!r} has no grasps yet (status {page['status']})", "part_id")
        total, recs = page["total"], page["records"]
        # the records are the store's JSON texts as written by replace_part, served as they are
        # (no decode / re-encode: this is the hot path); the response model documents them and
        # the tests check every record against it
        body = ("[" + ",".join(recs) + "]").encode()
        etag = '"' + hashlib.sha256(body).hexdigest()[:32] + '"'
        headers = {"ETag": etag, "Cache-Control": "no-cache", "X-Total-Count": str(total)}
        if offset + len(recs) < total:
            q = f"limit={limit}&offset={offset + len(recs)}" + (
                "" if stable_pose is None else f"&stable_pose={stable_pose}"
            )
            headers["Link"] = f'</v1/parts/{part_id}/grasps?{q}>; rel="next"'
        if _etag_matches(if_none_match, etag):
            return Response(status_code=304, headers=headers)
        return Response(body, media_type="application/json", headers=headers)

    @app.get(
        "/v1/parts/{part_id}/grasps",
        response_model=list[models.Grasp],
        responses={
            200: {"headers": list_headers},
            304: {"description": "not modified (If-None-Match matched the ETag)"},
            404: _ERR,
            409: _ERR,
            422: _ERR,
            503: _ERR,
        },  # fmt: skip
        tags=["grasps"],
    )
    async def grasps(
        request: Request,
        part_id: str = PathParam(max_length=PART_ID_MAX_LEN),
        stable_pose: int | None = Query(
            None, ge=0, le=POSE_MAX, description="only this stable pose (default: all, by pose then rank)"
        ),
        limit: int = Query(LIMIT_DEFAULT, ge=1, le=LIMIT_MAX, description="page size"),
        offset: int = Query(0, ge=0, le=OFFSET_MAX, description="grasps to skip"),
    ):
        """A part's ranked grasps (by stable pose, then rank), one page of them."""
        # async on purpose (both routes): two indexed reads from one WAL snapshot take
        # microseconds and never wait on a writer, so this hot path skips the thread-pool hop
        return grasps_response(part_id, stable_pose, limit, offset, request.headers.get("if-none-match"))

    # the plain, valid requests of this path skip FastAPI's machinery (FastGraspsRoute's docstring)
    app.router.routes.insert(0, FastGraspsRoute("/v1/parts/{part_id}/grasps", grasps_response))

    @app.get(
        "/v1/grasps/{grasp_id}",
        response_model=models.Grasp,
        responses={404: _ERR, 422: _ERR, 503: _ERR},
        tags=["grasps"],
    )
    def grasp(grasp_id: int = PathParam(ge=1, le=MAX_ID)):
        """One grasp of a current grasp set."""
        with store().snapshot() as st:
            g = st.grasp(grasp_id)
        if g is None:
            raise ApiError(404, f"grasp_id: no current grasp {grasp_id}", "grasp_id")
        return g

    # ------------------------------------------------------------------ plans

    def capture_points(folder: str):
        """The capture folder's CaptureCloud (pipeline.capture), or ApiError naming the field."""
        if root is None:
            raise ApiError(
                422, "capture: this server has no capture root (graspdb serve --capture-root DIR)", "capture"
            )
        path = (root / folder).resolve()
        if not path.is_relative_to(root):
            raise ApiError(422, "capture.folder: escapes the server's capture root", "capture.folder")
        if not path.is_dir():
            raise ApiError(422, f"capture.folder: no such capture folder {folder!r}", "capture.folder")
        try:
            from pipeline.capture import CaptureOptions, load_capture
        except ImportError:
            raise ApiError(
                501, "capture: stereo capture input is not available in this build (pipeline.capture)", "capture"
            ) from None
        try:
            return load_capture(path, unit="m", opt=CaptureOptions(**PICK_CAPTURE_ARGS))
        except (ValueError, OSError) as exc:
            raise ApiError(422, f"capture.folder: {str(exc).splitlines()[0]}", "capture.folder", fitness=0.0) from None

    from service.localize import ModelCache

    model_cache = ModelCache()  # registration models by part version (built once, at warm-up)
    branch_cache: dict = {}  # grasp_id -> IK branches of its joint targets (service.plan.recheck)

    def checked(h, grasps, R_am, part, params):
        """The grasps re-evaluated at the observed pose (service.plan.recheck) with the part's own
        engine settings; None when the grasps are for another hand than the server's."""
        if not grasps or grasps[0].get("hand_model", h.name) != h.name:
            return None
        return recheck(h, grasps, R_am, part["mass_kg"], part["friction"], int(params.get("K", 8)),
                       params.get("mode"), branch_cache)  # fmt: skip

    @app.post(
        "/v1/plan",
        response_model=models.Plan,
        responses={404: _ERR, 409: _ERR, 413: _ERR, 422: _ERR, 501: _ERR, 503: _ERR},
        tags=["plans"],
    )
    async def plan(req: models.PlanRequest):
        """A pick plan: the best stored grasp of the matching stable pose that still holds at the
        observed object pose (or at the pose localized in a stereo capture), placed by eq. (51)."""
        # the plan pool's threads are the ones the warm-up ran in: the engine's first dispatch in
        # a new thread is slow (measured: 70-110 ms, then 12 ms), so plans never meet a new thread
        return await asyncio.get_running_loop().run_in_executor(plan_pool, make_plan, req)

    def make_plan(req: models.PlanRequest) -> dict:
        t0 = time.perf_counter()
        times = {}
        if (req.object_pose is None) == (req.capture is None):
            raise ApiError(422, "object_pose: give exactly one of object_pose or capture", "object_pose")
        R_am = p_am = None
        if req.object_pose is not None:
            R_am = check_rotation(req.object_pose.rotation, "object_pose.rotation")
            p_am = np.asarray(req.object_pose.position_m, dtype=float)
        with store().snapshot() as st:  # every read of this request from one snapshot
            p = part_or_404(st, req.part_id)
            if p["grasps"] == 0:
                raise ApiError(
                    409, f"part_id: part {req.part_id!r} has no grasps yet (status {p['status']})", "part_id"
                )
            poses = st.stable_poses(req.part_id)
            params = st.params(req.part_id) or {}
            version = st.con.execute("SELECT current_version FROM parts WHERE id = ?", (req.part_id,)).fetchone()[0]
            best = {}
            for sp in poses:  # a capture plan may skip grasps that hit the scene: all of the pose's
                top = st.grasps(req.part_id, stable_pose=sp["stable_pose"], limit=None if req.capture else RECHECK_TOP)
                if top:
                    best[sp["stable_pose"]] = top
            model = model_cache.get(version)
            if req.capture is not None and model is None:
                geo = st.geometry(req.part_id)
                if geo is None:
                    raise ApiError(409, f"part_id: part {req.part_id!r} has no stored geometry to localize", "part_id")
                model = model_cache.put(version, geo, poses)
        times["store_s"] = time.perf_counter() - t0
        loc = None
        cap = None
        if req.capture is not None:
            t = time.perf_counter()
            cap = capture_points(req.capture.folder)
            times.update({f"capture_{k}": v for k, v in cap.stats.get("seconds", {}).items()})
            times["capture_s"] = time.perf_counter() - t
            scene, scene_n = cap.points_world, cap.normals_world
            if len(scene) < 30:
                raise ApiError(
                    422, f"capture: only {len(scene)} points of the part in the capture", "capture", fitness=0.0
                )
            from service.localize import localize_part

            t = time.perf_counter()
            try:
                res = localize_part(model, scene, scene_n, cap.floor)
            except ValueError as exc:
                raise ApiError(422, f"capture: {exc}", "capture", fitness=0.0) from None
            times["localize_s"] = time.perf_counter() - t
            fit, rmse = res["fitness"], res["inlier_rmse_m"]
            if fit < min_fitness:
                raise ApiError(422, f"capture: the part model does not match the capture (fitness {fit:.2f} < {min_fitness:.2f}, "
                                    f"inlier rmse {rmse * 1e3:.1f} mm)", "capture", fitness=fit, inlier_rmse_m=rmse)  # fmt: skip
            cov = res["coverage"]
            if cov < min_coverage:
                raise ApiError(422, f"capture: the part model does not match the capture (fitness {fit:.2f}, but only {cov:.0%} of "
                                    f"its upward faces are seen, < {min_coverage:.0%}): another or no part", "capture",
                               fitness=fit, inlier_rmse_m=rmse, coverage=cov)  # fmt: skip
            T = res["T"]
            R_am, p_am = T[:3, :3], T[:3, 3]
            loc = {"fitness": fit, "inlier_rmse_m": rmse, "points": int(len(scene)), "method": res["method"],
                   "hypotheses": res.get("hypotheses"), "coverage": cov}  # fmt: skip
        k, tilt, R_am = match_stable_pose(R_am, poses, req.stable_pose, tilt_tol_deg)  # a twin: the same part turned
        if k not in best:
            raise ApiError(409, f"stable_pose: part {req.part_id!r} has no grasps for stable pose {k}", "stable_pose")
        h = the_hand()
        t = time.perf_counter()
        top = best[k][:RECHECK_TOP]
        checks = checked(h, top, R_am, p, params)
        times["recheck_s"] = time.perf_counter() - t
        if checks is None:
            if req.capture is not None:
                raise ApiError(409, f"part_id: grasps of {req.part_id!r} are for hand model {best[k][0]['hand_model']!r}, "
                                    f"the server checks scenes for {h.name!r}", "part_id")  # fmt: skip
            holding = [(g, None) for g in top]
        else:
            holding = [(g, c) for g, c in zip(top, checks) if c["holds"]]
        if not holding:
            m = max(c["margin_N"] for c in checks)
            raise ApiError(
                422,
                f"object_pose: none of the {len(top)} best grasps of stable pose {k} holds at the observed pose "
                f"(tilt {tilt:.1f}°; best V* {m:.2f} N, a grasp holds while V* > 0)",
                "object_pose",
                rechecked=[
                    {
                        "grasp_id": int(g["grasp_id"]),
                        "holds": c["holds"],
                        **{k: (c[k] if np.isfinite(c[k]) else None) for k in ("margin_N", "xi_N")},
                    }
                    for g, c in zip(top, checks)
                ],
            )  # fmt: skip  (JSON has no -inf: unreachable is null)
        check = None
        if req.capture is None:
            g, q = holding[0]
            out = plan_grasp(g, p_am, R_am)
        else:  # the planned hand against the captured scene: the first free grasp that holds
            t = time.perf_counter()
            part_a = model.points @ R_am.T + p_am
            g, out, check = first_free(h, [g for g, _ in holding], p_am, R_am, cap.scene_world, part_a, scene_margin_m,
                                       floor=cap.floor, part_cloud=cap.points_world)  # fmt: skip
            times["scene_check_s"] = time.perf_counter() - t
            if g is None:
                raise ApiError(409, f"capture: none of the {len(holding)} grasps of stable pose {k} that hold clears the captured "
                                    f"scene by {scene_margin_m * 1e3:g} mm (best {check['clearance_m'] * 1e3:.1f} mm)", "capture")  # fmt: skip
            q = next(c for gg, c in holding if gg is g)
        times["total_s"] = time.perf_counter() - t0
        at_pose = None if q is None else {"margin_N": q["margin_N"], "xi_N": q["xi_N"], "tilt_deg": tilt}
        return dict(out, grasp=g, stable_pose=k, tilt_deg=tilt, localization=loc, scene_check=check,
                    quality_at_pose=at_pose, timings_s=times,
                    object_pose={"position_m": p_am.tolist(), "rotation": R_am.tolist()})  # fmt: skip

    # ------------------------------------------------------------------ runs

    @app.post(
        "/v1/runs",
        response_model=models.Run,
        status_code=202,
        responses={401: _ERR, 403: _ERR, 413: _ERR, 422: _ERR, 503: _ERR},
        dependencies=[Depends(require_token)],
        tags=["runs"],
    )
    def start_run(req: models.RunRequest):
        """Start a precompute of a catalog (a file on the server, inside its --catalog-root) in a
        subprocess; follow it with GET /v1/runs/{id}, stop it with POST /v1/runs/{id}/cancel."""
        cat = Path(req.catalog)
        try:
            if cat_root is not None:
                cat = (cat_root / cat).resolve()  # relative to the root; an absolute path stays itself
                if not cat.is_relative_to(cat_root):
                    raise ApiError(422, "catalog: outside the server's --catalog-root", "catalog")
            ok = cat.is_file()
        except (OSError, ValueError):
            ok = False
        if not ok:
            raise ApiError(422, f"catalog: no such catalog file {req.catalog!r}", "catalog")
        cat = cat.resolve()
        with Store(db_path) as wst:
            run_id = wst.start_run(str(cat), 0)
            row = wst.run(run_id)
        log_path = db_path.with_name(f"{db_path.name}.run-{run_id}.log")
        cmd = [sys.executable, "-m", "pipeline.precompute", str(cat), "--db", str(db_path.resolve()),
               "--run-id", str(run_id), "--max-poses", str(req.max_poses), "--candidates", str(req.candidates),
               "--min-pose-probability", repr(req.min_pose_probability), "--rank", req.rank]  # fmt: skip
        if req.executor == "ray":
            cmd += ["--executor", "ray"] + (["--address", ray_address] if ray_address else [])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO_ROOT), os.environ.get("PYTHONPATH")])))
        with open(log_path, "wb") as fh:
            # its own process group: a cancel stops it and whatever it started (a local Ray instance)
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=REPO_ROOT,
                                    env=env, start_new_session=True)  # fmt: skip
        app.state.runs[run_id] = proc
        threading.Thread(target=_reap, args=(db_path, run_id, proc, app.state.cancelled), daemon=True).start()
        return row

    app.state.runs = {}
    app.state.cancelled = set()

    # ------------------------------------------------------------------ warm-up

    ready = {"done": not warm, "seconds": None, "error": None}
    plan_pool = ThreadPoolExecutor(PLAN_THREADS, thread_name_prefix="graspdb-plan")
    app.state.plan_pool = plan_pool
    app.state.ready = ready

    def warm_up() -> None:
        """Everything a plan calls, once per part with grasps, before /readyz says ready: the
        engine's re-evaluation at a few tilts (its kernels compiled or loaded from the JAX
        cache), the scene check, the registration models of the part versions (dense cloud,
        KD-tree, FPFH) and a prior registration on the model's own points; the slow imports."""
        t0 = time.perf_counter()
        try:
            import cv2  # noqa: F401  (imported once here, not in the first request)
            import open3d  # noqa: F401

            from service.localize import localize_part

            h = the_hand()
            with store().snapshot() as st:
                work = []
                for p in st.parts():
                    if not p["grasps"]:
                        continue
                    poses = st.stable_poses(p["id"])
                    version = st.con.execute("SELECT current_version FROM parts WHERE id = ?", (p["id"],)).fetchone()[0]
                    tops = {sp["stable_pose"]: st.grasps(p["id"], stable_pose=sp["stable_pose"], limit=RECHECK_TOP)
                            for sp in poses}  # fmt: skip
                    geo = st.geometry(p["id"]) if root is not None else None
                    work.append((p, poses, st.params(p["id"]) or {}, version, tops, geo))
            for p, poses, params, version, tops, geo in work:
                for sp in poses:
                    top = tops.get(sp["stable_pose"])
                    if not top:
                        continue
                    R = np.asarray(sp["rotation"], float)
                    for ax in ((0.0, 0.0, 0.0), (0.08, 0.0, 0.0), (0.0, -0.15, 0.0)):  # level and tilted
                        from scipy.spatial.transform import Rotation

                        checked(h, top, Rotation.from_rotvec(ax).as_matrix() @ R, p, params)
                    floor = np.array([[x, y, -0.05] for x in (-0.1, 0.1) for y in (-0.1, 0.1)])
                    first_free(
                        h, top[:1], np.zeros(3), R, floor, floor[:1], scene_margin_m, floor=[0.0, 0.0, 1.0, 0.06]
                    )
                if geo is not None:
                    model = model_cache.get(version) or model_cache.put(version, geo, poses)
                    model.fpfh()
                    R0, z0 = model.poses[0]
                    X = model.points @ R0.T - [0.0, 0.0, z0]
                    N = model.normals @ R0.T
                    vis = N[:, 2] > -0.2  # what cameras above see
                    localize_part(model, X[vis], N[vis], np.array([0.0, 0.0, 1.0, 0.0]))
            if root is not None:  # the rig's rectification maps (one calibration per rig, kept by pipeline.capture)
                import itertools

                from pipeline.capture import _rectification, load_views

                for cal in itertools.islice(root.rglob("calibration.yaml"), 6):
                    try:
                        for v in load_views(cal.parent.parent if cal.parent.name.startswith("view-") else cal.parent):
                            _rectification(v)
                    except (ValueError, OSError):
                        continue
        except Exception as exc:  # a warm-up failure must not keep the server down: requests still work
            log.warning("warm-up failed: %s", exc)
            ready["error"] = str(exc)
        ready["seconds"] = time.perf_counter() - t0

    def warm_threads() -> None:
        """warm_up in one of the plan pool's threads, the pose-plan path in each of the others
        (each thread has its read connection and its engine dispatch state)."""
        barrier = threading.Barrier(PLAN_THREADS)

        def one(k):
            barrier.wait()  # every task in its own thread of the pool
            if k == 0:
                warm_up()
            barrier.wait()
            if k > 0:
                try:
                    warm_pose_plans()
                except Exception as exc:  # as warm_up: requests still work
                    log.warning("warm-up: %s", exc)
            barrier.wait()
            if k == 0:
                ready["done"] = True
                log.info("plan path warm in %.1f s", ready["seconds"])

        for k in range(PLAN_THREADS):
            plan_pool.submit(one, k)

    def warm_pose_plans() -> None:
        h = the_hand()
        with store().snapshot() as st:
            for p in st.parts():
                if not p["grasps"]:
                    continue
                params = st.params(p["id"]) or {}
                for sp in st.stable_poses(p["id"]):
                    top = st.grasps(p["id"], stable_pose=sp["stable_pose"], limit=RECHECK_TOP)
                    if top:
                        checked(h, top, np.asarray(sp["rotation"], float), p, params)

    if warm:
        app.router.on_startup.append(warm_threads)

    @app.get("/v1/runs", response_model=list[models.Run], responses={422: _ERR, 503: _ERR}, tags=["runs"])
    def list_runs(response: Response, limit: int = Query(LIMIT_DEFAULT, ge=1, le=LIMIT_MAX),
                  offset: int = Query(0, ge=0, le=OFFSET_MAX)):  # fmt: skip
        """The precompute runs, newest first (paged: limit, offset; X-Total-Count)."""
        with store().snapshot() as st:
            rows, total = st.runs(limit, offset)
        response.headers["X-Total-Count"] = str(total)
        return rows

    @app.get("/v1/runs/{run_id}", response_model=models.Run, responses={404: _ERR, 422: _ERR, 503: _ERR}, tags=["runs"])
    def get_run(run_id: int = PathParam(ge=1, le=MAX_ID)):
        """A precompute run's progress."""
        with store().snapshot() as st:
            r = st.run(run_id)
        if r is None:
            raise ApiError(404, f"run_id: no run {run_id}", "run_id")
        return r

    def cancel(run_id: int):
        with store().snapshot() as st:
            r = st.run(run_id)
        if r is None:
            raise ApiError(404, f"run_id: no run {run_id}", "run_id")
        proc = app.state.runs.get(run_id)
        if r["status"] != "running" or proc is None or proc.poll() is not None:
            what = r["status"] if r["status"] != "running" else "not started by this server process"
            raise ApiError(409, f"run_id: run {run_id} is not running here ({what})", "run_id")
        app.state.cancelled.add(run_id)
        _stop(proc)
        with Store(db_path) as wst:  # the run is over: its last counts stay, the status says why
            r = wst.run(run_id)
            # 'failed': what the driver writes when it is stopped; 'done': it finished on its own meanwhile
            if r["status"] in ("running", "failed"):
                wst.update_run(run_id, r["parts_done"], r["parts_failed"], status="cancelled")
            return wst.run(run_id)

    cancel_doc = dict(
        response_model=models.Run,
        responses={401: _ERR, 403: _ERR, 404: _ERR, 409: _ERR, 422: _ERR, 503: _ERR},
        dependencies=[Depends(require_token)],
        tags=["runs"],
    )

    @app.post("/v1/runs/{run_id}/cancel", **cancel_doc)
    def cancel_run(run_id: int = PathParam(ge=1, le=MAX_ID)):
        """Stop a running precompute (its process and the Ray job it drives): the part in flight
        is not stored, the parts already stored stay; the status becomes cancelled. 409 when the
        run is not running in this server."""
        return cancel(run_id)

    @app.delete("/v1/runs/{run_id}", **cancel_doc)
    def delete_run(run_id: int = PathParam(ge=1, le=MAX_ID)):
        """The same as POST /v1/runs/{run_id}/cancel (the run's record stays)."""
        return cancel(run_id)

    return app


#: Seconds a cancelled run's process gets to end on SIGTERM before SIGKILL.
CANCEL_GRACE_S = 10.0


def _stop(proc: subprocess.Popen) -> None:
    """End a run's process group: SIGTERM, then SIGKILL after CANCEL_GRACE_S. A part being
    stored is one SQLite transaction, so it is committed whole or not at all."""
    import signal

    for sig, wait in ((signal.SIGTERM, CANCEL_GRACE_S), (signal.SIGKILL, 30.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=wait)
            break
        except subprocess.TimeoutExpired:
            continue
    try:  # what else the run started in its group (a local Ray instance's processes)
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _reap(db_path: Path, run_id: int, proc: subprocess.Popen, cancelled: set = frozenset()) -> None:
    """Wait for a run's subprocess; a run it left 'running' is marked failed (it died early) or
    cancelled (it was stopped through the service)."""
    proc.wait()
    try:
        with Store(db_path) as st:
            r = st.run(run_id)
            if r is not None and run_id in cancelled and r["status"] in ("running", "failed"):
                st.update_run(run_id, r["parts_done"], r["parts_failed"], status="cancelled")
            elif r is not None and r["status"] == "running":
                st.update_run(run_id, r["parts_done"], r["parts_failed"], status="failed")
    except (StoreError, sqlite3.Error) as exc:
        log.warning("run %s: could not record its end: %s", run_id, exc)
