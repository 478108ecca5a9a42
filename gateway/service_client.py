"""The gateway's side of the service's wire contract: stage posts and the schema, over
HTTP (httpx) or gRPC (grpc.aio), with failures sorted into *retry* and *give up*."""

from __future__ import annotations

import logging

from koopline.model_store.schema import StageSchema
from koopline.service.contracts import MeasurementRequest, MeasurementResponse, SchemaResponse

log = logging.getLogger(__name__)

__all__ = ["ServiceClient", "ServiceRefused", "ServiceUnavailable", "connect_service"]


class ServiceUnavailable(Exception):
    """Down, timed out, overloaded or not ready: worth retrying within the product's window."""


class ServiceRefused(Exception):
    """The service answered that this post is wrong (4xx): retrying cannot help."""


Commands = dict[int, dict[str, float]]
"""stage -> {controllable input: absolute set point}"""


class ServiceClient:
    """One connection to the service; :meth:`post` returns the answer's set points."""

    async def schema(self) -> StageSchema:
        raise NotImplementedError

    async def post(self, stage: int, body: dict, idempotency_key: str) -> Commands:
        raise NotImplementedError

    async def close(self) -> None:
        """Release the connection."""


def _setpoints(commands: dict) -> Commands:
    return {int(k): {n: float(c["setpoint"]) for n, c in cmds.items()}
            for k, cmds in commands.items()}


class _Http(ServiceClient):
    def __init__(self, url: str, token: str | None, timeout_s: float):
        import httpx

        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._c = httpx.AsyncClient(base_url=url.rstrip("/"), headers=headers, timeout=timeout_s)

    async def _get(self, path: str):
        import httpx

        try:
            return await self._c.get(path)
        except httpx.HTTPError as e:
            raise ServiceUnavailable(f"GET {path}: {type(e).__name__}: {e}") from e

    async def schema(self) -> StageSchema:
        r = await self._get("/schema")
        if r.status_code != 200:
            raise (ServiceUnavailable if r.status_code >= 500 else ServiceRefused)(
                f"GET /schema: HTTP {r.status_code}: {r.text[:200]}")
        return StageSchema.model_validate(SchemaResponse.model_validate_json(r.content).schema_)

    async def post(self, stage: int, body: dict, idempotency_key: str) -> Commands:
        import httpx

        req = MeasurementRequest.model_validate(body)
        try:
            r = await self._c.post(f"/stages/{stage}/measurements",
                                   content=req.model_dump_json(exclude_none=True),
                                   headers={"Content-Type": "application/json",
                                            "Idempotency-Key": idempotency_key})
        except httpx.HTTPError as e:
            raise ServiceUnavailable(f"{type(e).__name__}: {e}") from e
        if r.status_code == 200:
            return _setpoints(MeasurementResponse.model_validate_json(r.content)
                              .model_dump(by_alias=True)["commands"])
        msg = f"HTTP {r.status_code}: {r.text[:300]}"
        if r.status_code in (408, 429) or r.status_code >= 500:
            raise ServiceUnavailable(msg)
        raise ServiceRefused(msg)

    async def close(self) -> None:
        await self._c.aclose()


class _Grpc(ServiceClient):
    def __init__(self, target: str, url: str, token: str | None, timeout_s: float):
        import grpc
        from koopline.service.grpc_api.codegen import stubs

        self._grpc = grpc
        self._pb2, pb2_grpc = stubs()
        self._channel = grpc.aio.insecure_channel(target)
        self._stub = pb2_grpc.QualityControlStub(self._channel)
        self._md = (("authorization", f"Bearer {token}"),) if token else ()
        self._timeout = timeout_s
        self._http_schema = _Http(url, token, timeout_s)  # the schema is served over HTTP

    def _fail(self, e) -> Exception:
        code = e.code()
        retry = (self._grpc.StatusCode.UNAVAILABLE, self._grpc.StatusCode.DEADLINE_EXCEEDED,
                 self._grpc.StatusCode.RESOURCE_EXHAUSTED, self._grpc.StatusCode.INTERNAL)
        return (ServiceUnavailable if code in retry else ServiceRefused)(
            f"gRPC {code.name}: {e.details()}")

    async def schema(self) -> StageSchema:
        return await self._http_schema.schema()

    async def post(self, stage: int, body: dict, idempotency_key: str) -> Commands:
        pb2 = self._pb2
        msg = pb2.MeasurementRequest(
            stage=stage, product_id=body["product_id"], line_id=body["line_id"],
            measurements=body["measurements"], quality=body.get("quality") or {},
            downstream_nominal={k: pb2.Values(values=v)
                                for k, v in body.get("downstream_nominal", {}).items()})
        try:
            r = await self._stub.PostMeasurements(
                msg, timeout=self._timeout,
                metadata=(*self._md, ("idempotency-key", idempotency_key)))
        except self._grpc.aio.AioRpcError as e:
            raise self._fail(e) from e
        return {int(k): {n: float(c.setpoint) for n, c in sc.inputs.items()}
                for k, sc in r.commands.items()}

    async def close(self) -> None:
        await self._channel.close()
        await self._http_schema.close()


def connect_service(*, url: str | None, grpc: str | None, token: str | None,
                    timeout_s: float) -> ServiceClient:
    """A client of the service at `url` (HTTP); stage posts over gRPC to `grpc`
    (host:port) when given (the schema is read over HTTP either way)."""
    if not url:
        raise ValueError("the gateway needs the service's HTTP URL (for GET /schema)")
    return _Grpc(grpc, url, token, timeout_s) if grpc else _Http(url, token, timeout_s)
