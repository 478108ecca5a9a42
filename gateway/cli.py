"""`koopline gateway`: the PLC (OPC UA) <-> koopline service gateway."""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger("koopline.gateway")


def register(sub: argparse._SubParsersAction) -> None:
    g = sub.add_parser(
        "gateway", help="PLC (OPC UA) <-> koopline service gateway",
        description="Subscribe to a PLC's product-passed events over OPC UA (nodes named by "
        "a tag map, see gateway/README.md), post each product's stage measurements to the "
        "service, and write the answered set points back before the product reaches each "
        "stage.  Settings also come from KOOPLINE_GATEWAY_* (the OPC UA password: "
        "KOOPLINE_GATEWAY_OPCUA_PASSWORD, the service token: KOOPLINE_GATEWAY_SERVICE_TOKEN).")
    g.add_argument("--opcua", dest="opcua_url", help="PLC endpoint, opc.tcp://host:port/path")
    g.add_argument("--map", required=True, help="tag map (TOML)")
    g.add_argument("--service", dest="service_url", help="service base URL (GET /schema; "
                   "posts unless --grpc)")
    g.add_argument("--grpc", dest="service_grpc", metavar="HOST:PORT",
                   help="post over gRPC to this address")
    g.add_argument("--user", dest="opcua_user", help="OPC UA user name")
    g.add_argument("--password-file", help="file holding the OPC UA password")
    g.add_argument("--token-file", help="file holding the service API token")
    g.add_argument("--insecure", dest="opcua_insecure", action="store_true", default=None,
                   help="no encryption, anonymous session (a PLC that offers it)")
    g.add_argument("--certs", dest="cert_dir", help="folder of the gateway's OPC UA key and "
                   "certificate (generated when missing)")
    g.add_argument("--line-id", dest="line_id")
    g.add_argument("--lead", dest="lead_s", type=float,
                   help="write a set point this long before its product arrives [line s]")
    g.add_argument("--hold", dest="hold_s", type=float,
                   help="hold set points this long without a fresh command, then return "
                   "to the recipe [line s]")
    g.add_argument("--timeout", dest="timeout_s", type=float, help="service request time-out [s]")
    g.add_argument("--health-port", dest="health_port", type=int,
                   help="port of /metrics and /healthz (0: off)")
    g.add_argument("--log-format", choices=("json", "text"), default="json")
    g.set_defaults(func=_run)


def _secret(path: str | None, what: str) -> str | None:
    from pathlib import Path

    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{what} file {p} does not exist")
    value = p.read_text().strip()
    if not value:
        raise ValueError(f"{what} file {p} is empty")
    return value


def _run(args) -> int:
    import asyncio

    from koopline.gateway.logs import use_json_logs
    from koopline.gateway.settings import GatewaySettings
    from koopline.gateway.tagmap import load_tag_map
    from pydantic import ValidationError

    given = {k: v for k, v in vars(args).items() if v is not None and k in
             GatewaySettings.model_fields}
    if (pw := _secret(args.password_file, "--password-file")) is not None:
        given["opcua_password"] = pw
    if (tok := _secret(args.token_file, "--token-file")) is not None:
        given["service_token"] = tok
    try:
        settings = GatewaySettings(**given)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"]) or "settings"
        raise ValueError(f"gateway settings: {where}: {first['msg']}") from None
    tags = load_tag_map(args.map)
    if args.log_format == "json":
        use_json_logs()
    logging.getLogger("asyncua").setLevel(logging.WARNING)
    return asyncio.run(_serve(settings, tags))


async def _serve(settings, tags) -> int:
    import asyncio
    import signal

    from koopline.gateway.gateway import Gateway
    from koopline.gateway.metrics import GatewayMetrics, serve_health
    from koopline.gateway.service_client import connect_service

    service = connect_service(
        url=settings.service_url, grpc=settings.service_grpc, timeout_s=settings.timeout_s,
        token=settings.service_token.get_secret_value() if settings.service_token else None)
    metrics = GatewayMetrics()
    gw = Gateway(settings, tags, service, metrics)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, gw.stop)
    health = None
    if settings.health_port:
        health = await serve_health(settings.health_host, settings.health_port, metrics,
                                    gw.health)
    try:
        await gw.load_schema()
        log.info("tag map checked against the served schema (%d stages)",
                 len(gw.schema.stages))
        await gw.run()
    finally:
        if health is not None:
            health.close()
        await service.close()
    log.info("gateway stopped")
    return 0
