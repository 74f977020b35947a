"""The HTTP trigger (FastAPI, served by uvicorn in a thread of the orchestrator process).

    POST   /runs              {"crop": "blackberry", "max_targets": 3, "options": {...}} -> 201 {run_id}
    GET    /runs              recent runs
    GET    /runs/{run_id}     state, current step, per-target results (pipeline and graded scores)
    POST   /runs/{run_id}/cancel
    POST   /estop             {"reason": "..."}  publish an engaged e-stop (real-time), abort the run
    DELETE /estop             publish a cleared e-stop; engaged stays true while a device still latches it
    GET    /health            which services are alive, each device link, the e-stop as every party holds it
    GET    /docs              the OpenAPI page (/openapi.json)
    GET    /, /console/       the operator console (services/orchestrator/console)

Loopback by default. With ``http.token`` set (required off loopback) every endpoint but the
OpenAPI page needs ``Authorization: Bearer <token>``. Bodies over ``http.max_body_bytes`` get
413 before they are parsed.
"""

from __future__ import annotations

import hmac
import logging
import socket
import threading

from fastapi import Depends, FastAPI, HTTPException, Path, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, create_model

from services.common.config import ConfigError
from services.orchestrator.console import mount_console
from services.orchestrator.models import RunRefused, RunRequest
from services.orchestrator.orchestrator import Orchestrator
from services.orchestrator.settings import HttpSettings, OrchestratorSettings, is_loopback

log = logging.getLogger("harvest.orchestrator.http")
RUN_ID = Path(pattern=r"^[A-Za-z0-9_-]{1,64}$", description="run id as POST /runs returned it")
#: Most runs ``GET /runs`` lists at once.
MAX_LIST_LIMIT = 1000


class Problem(BaseModel):
    """The body of every 4xx/5xx reply: why, and for a refused run the one that is active."""

    detail: str | list
    active_run: str | None = None


def _problem(description: str) -> dict:
    return {"model": Problem, "description": description}


#: What each endpoint can answer besides success, declared in the OpenAPI document.
RUN_REFUSALS = {409: _problem("an e-stop is engaged or latched by a device, a device link is down, or a run "
                              "is active (``active_run``)"),
                422: _problem("unknown crop, too many targets, or a malformed body"),
                503: _problem("a required service is not alive, or a device link is still starting")}
NOT_FOUND = {404: _problem("no such run")}
NOT_ACTIVE = {409: _problem("the run is not active")}


def run_request_model(crops: list[str]) -> type[RunRequest]:
    """``RunRequest`` with the crops this orchestrator loaded declared as an enum in the OpenAPI
    document. Validation of the name stays admission's, so an unknown crop gets the 422 that
    names the known ones."""
    return create_model("RunRequest", __base__=RunRequest,
                        crop=(str, Field(min_length=1, max_length=64, json_schema_extra={"enum": sorted(crops)},
                                         description="a crop profile loaded by this orchestrator")))


class EStopBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    reason: str = Field("", max_length=512)


class BodyLimit:
    """ASGI middleware: refuse a body over ``max_bytes`` with 413 before any handler reads it.
    A declared Content-Length is checked at once; an undeclared (chunked) body is read up to the
    limit and replayed."""

    def __init__(self, app, max_bytes: int):
        self.app, self.max_bytes = app, max_bytes

    async def _reply(self, send, status: int, detail: str) -> None:
        body = ('{"detail":"%s"}' % detail).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                length = int(declared)
            except ValueError:
                return await self._reply(send, 400, "invalid Content-Length")
            if length > self.max_bytes:
                return await self._reply(send, 413, f"body over {self.max_bytes} bytes")
            return await self.app(scope, receive, send)
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                return await self._reply(send, 413, f"body over {self.max_bytes} bytes")
            chunks.append(chunk)
            if not message.get("more_body"):
                break
        body = b"".join(chunks)
        sent = False

        async def replay():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)


def create_app(orch: Orchestrator, http: HttpSettings) -> FastAPI:
    """The FastAPI application over one :class:`Orchestrator`."""
    token = http.token.get_secret_value().encode() if http.token else None

    def authorise(request: Request) -> None:
        if token is None:
            return
        given = request.headers.get("authorization", "")
        scheme, _, value = given.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(), token):
            raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})

    app = FastAPI(title="Harvest orchestrator", version="1",
                  description="Start, watch and stop harvest runs; e-stop; service health.",
                  dependencies=[Depends(authorise)])
    app.add_middleware(BodyLimit, max_bytes=http.max_body_bytes)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError):
        # The default handler echoes the input back, and JSON cannot carry the NaN or Infinity a
        # client may have sent: that became a 500. Where and why is enough for the client.
        errors = [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", "")),
                   "type": str(e.get("type", ""))} for e in exc.errors()]
        return JSONResponse(status_code=422, content={"detail": errors})

    def start_run(body):
        try:
            run_id = orch.submit(body)
        except RunRefused as exc:
            content = {"detail": str(exc)}
            if exc.run_id:
                content["active_run"] = exc.run_id
            return JSONResponse(status_code=exc.code, content=content)
        return {"run_id": run_id, "url": f"/runs/{run_id}"}

    # The body's model is made here (its crop enum is this orchestrator's), so its annotation is
    # set as the class itself: a string annotation would be looked up in the module and missed.
    start_run.__annotations__["body"] = run_request_model(list(orch.settings.crops))
    app.post("/runs", status_code=201, summary="Start a harvest run", responses=RUN_REFUSALS)(start_run)

    @app.get("/runs", summary="Recent runs")
    def list_runs(limit: int = Query(50, ge=1, le=MAX_LIST_LIMIT, description="how many, newest first")):
        return [{"run_id": r.run_id, "crop": r.crop, "kind": r.kind, "state": r.state, "reason": r.reason,
                 "started_ns": r.started_ns, "ended_ns": r.ended_ns} for r in orch.store.runs(limit)]

    @app.get("/runs/{run_id}", summary="A run's state, current step and per-target results", responses=NOT_FOUND)
    def get_run(run_id: str = RUN_ID):
        status = orch.status(run_id)
        if status is None:
            raise HTTPException(404, f"no run {run_id}")
        return status

    @app.post("/runs/{run_id}/cancel", status_code=202, summary="Stop a run after the step in progress",
              responses={**NOT_FOUND, **NOT_ACTIVE})
    def cancel_run(run_id: str = RUN_ID):
        if orch.cancel(run_id):
            return {"run_id": run_id, "cancelling": True}
        if orch.store.run(run_id) is None:
            raise HTTPException(404, f"no run {run_id}")
        raise HTTPException(409, f"run {run_id} is not active")

    @app.post("/estop", summary="Engage the software e-stop (not a safety-rated stop)")
    def engage_estop(body: EStopBody | None = None):
        orch.engage_estop((body.reason if body else "") or "e-stop over HTTP")
        return {"engaged": True}

    @app.delete("/estop", summary="Clear the software e-stop")
    def clear_estop():
        # Engaged stays true while a device still reports its latch (runs are refused, 409).
        if orch.clear_estop():
            return {"engaged": False}
        return {"engaged": True, "latched_by": orch.estop.parties()["latched_by"]}

    @app.get("/health", summary="Which services are alive, each device link, the e-stop as every party holds it")
    def health():
        return orch.health()

    mount_console(app, orch)
    return app


class HttpServer:
    """uvicorn in a daemon thread on a socket bound here (so port 0 picks a free port)."""

    def __init__(self, app: FastAPI, host: str, port: int):
        import uvicorn

        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.host, self.port = host, self.sock.getsockname()[1]
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off")
        self.server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                        name="http", daemon=True)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def start(self, timeout_s: float = 10.0) -> "HttpServer":
        self._thread.start()
        import time

        deadline = time.monotonic() + timeout_s
        while not self.server.started and time.monotonic() < deadline and self._thread.is_alive():
            time.sleep(0.02)
        if not self.server.started:
            raise RuntimeError(f"HTTP server did not start on {self.url}")
        log.info("HTTP trigger on %s", self.url)
        return self

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def stop(self) -> None:
        self.server.should_exit = True
        self._thread.join(timeout=5)
        self.sock.close()


def serve_http(orch: Orchestrator, settings: OrchestratorSettings) -> HttpServer:
    """Start the trigger; refuses a non-loopback address without a token."""
    http = settings.http
    if not is_loopback(http.host) and http.token is None:
        raise ValueError(f"refusing to serve HTTP on {http.host} without http.token")
    try:
        server = HttpServer(create_app(orch, http), http.host, http.port)
    except OSError as exc:
        raise ConfigError(f"cannot listen on {http.host}:{http.port}: {exc.strerror or exc}") from None
    return server.start()
