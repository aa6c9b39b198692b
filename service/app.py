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

import hashlib
import hmac
import logging
import os
import sqlite3
import subprocess
import sys
import threading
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
    SCENE_MARGIN_M,
    TILT_TOL_DEG,
    PlanError,
    check_rotation,
    first_free,
    match_stable_pose,
    plan_grasp,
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
               ray_address: str | None = None, scene_margin_m: float = SCENE_MARGIN_M, hand=None) -> FastAPI:  # fmt: skip
    """The FastAPI app over the grasp database ``db_path`` (which must exist: StoreError otherwise).

    token : the bearer token for mutations (None: mutations are refused with 403)
    capture_root : folder under which plan requests may name stereo capture folders (None: off)
    max_body_bytes : request body limit; tilt_tol_deg : stable-pose match tolerance [deg];
    min_fitness : the smallest localization fitness accepted for a capture plan.
    catalog_root : folder that run requests' catalogs must lie in (None: any file the server can read)
    ray_address : the Ray cluster of runs with ``executor: ray`` (None: a local Ray instance per run)
    scene_margin_m : the smallest clearance of a capture plan's hand to the captured scene [m];
    hand : the hand model of the stored grasps (default: the paper's hand).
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
        """The database can be read."""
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

    def capture_points(folder: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
            from pipeline.capture import capture_scene
        except ImportError:
            raise ApiError(
                501, "capture: stereo capture input is not available in this build (pipeline.capture)", "capture"
            ) from None
        try:
            pts, nrm, scene = capture_scene(path, unit="m")
        except (ValueError, OSError) as exc:
            raise ApiError(422, f"capture.folder: {str(exc).splitlines()[0]}", "capture.folder") from None
        return np.asarray(pts, dtype=float), np.asarray(nrm, dtype=float), np.asarray(scene, dtype=float)

    @app.post(
        "/v1/plan",
        response_model=models.Plan,
        responses={404: _ERR, 409: _ERR, 413: _ERR, 422: _ERR, 501: _ERR, 503: _ERR},
        tags=["plans"],
    )
    def plan(req: models.PlanRequest):
        """A pick plan: the best stored grasp of the matching stable pose, placed at the observed
        object pose (or at the pose localized in a stereo capture) by eq. (51)."""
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
            best = {}
            for sp in poses:  # a capture plan may skip grasps that hit the scene: all of the pose's
                top = st.grasps(req.part_id, stable_pose=sp["stable_pose"], limit=None if req.capture else 1)
                if top:
                    best[sp["stable_pose"]] = top
            geo = st.geometry(req.part_id) if req.capture is not None else None
        loc = None
        if req.capture is not None:
            if geo is None:
                raise ApiError(409, f"part_id: part {req.part_id!r} has no stored geometry to localize", "part_id")
            scene, scene_n, scene_all = capture_points(req.capture.folder)
            if len(scene) < 30:
                raise ApiError(
                    422, f"capture: only {len(scene)} points of the part in the capture", "capture", fitness=0.0
                )
            from service.localize import localize

            try:
                T, fit, rmse = localize(geo["points"], geo["normals"], scene, scene_n)
            except ValueError as exc:
                raise ApiError(422, f"capture: {exc}", "capture") from None
            if fit < min_fitness:
                raise ApiError(422, f"capture: the part model does not match the capture (fitness {fit:.2f} < {min_fitness:.2f}, "
                                    f"inlier rmse {rmse * 1e3:.1f} mm)", "capture", fitness=fit, inlier_rmse_m=rmse)  # fmt: skip
            R_am, p_am = T[:3, :3], T[:3, 3]
            loc = {"fitness": fit, "inlier_rmse_m": rmse, "points": int(len(scene))}
        k, tilt = match_stable_pose(R_am, poses, req.stable_pose, tilt_tol_deg)
        if k not in best:
            raise ApiError(409, f"stable_pose: part {req.part_id!r} has no grasps for stable pose {k}", "stable_pose")
        check = None
        if req.capture is None:
            g = best[k][0]
            out = plan_grasp(g, p_am, R_am)
        else:  # the planned hand against the captured scene: the first free grasp of the pose
            h = the_hand()
            if best[k][0].get("hand_model", h.name) != h.name:
                raise ApiError(409, f"part_id: grasps of {req.part_id!r} are for hand model {best[k][0]['hand_model']!r}, "
                                    f"the server checks scenes for {h.name!r}", "part_id")  # fmt: skip
            part_a = np.asarray(geo["points"], float) @ R_am.T + p_am
            g, out, check = first_free(h, best[k], p_am, R_am, scene_all, part_a, scene_margin_m)
            if g is None:
                raise ApiError(409, f"capture: none of the {len(best[k])} grasps of stable pose {k} clears the captured scene by "
                                    f"{scene_margin_m * 1e3:g} mm (best {check['clearance_m'] * 1e3:.1f} mm)", "capture")  # fmt: skip
        return dict(out, grasp=g, stable_pose=k, tilt_deg=tilt, localization=loc, scene_check=check,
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
               "--run-id", str(run_id), "--max-poses", str(req.max_poses), "--candidates", str(req.candidates)]  # fmt: skip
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
