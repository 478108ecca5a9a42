"""Typed settings of one gateway process (``KOOPLINE_GATEWAY_*``; CLI flags override)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["GatewaySettings"]


class GatewaySettings(BaseSettings):
    """Configuration of ``koopline gateway`` (env prefix ``KOOPLINE_GATEWAY_``)."""

    model_config = SettingsConfigDict(env_prefix="KOOPLINE_GATEWAY_", extra="forbid")

    opcua_url: str = Field(default="opc.tcp://127.0.0.1:4840/koopline/plc",
                           description="the PLC's OPC UA endpoint")
    opcua_user: str | None = Field(default=None, description="OPC UA user name")
    opcua_password: SecretStr | None = Field(default=None, description="OPC UA password")
    opcua_insecure: bool = Field(
        default=False, description="connect without encryption and anonymously (only to a "
        "PLC that offers it)")
    cert_dir: Path = Field(default=Path("out/gateway-certs"),
                           description="the gateway's OPC UA client key and certificate "
                           "(generated when missing)")
    service_url: str | None = Field(default=None, description="koopline service HTTP base URL")
    service_grpc: str | None = Field(default=None, description="post over gRPC to this host:port")
    service_token: SecretStr | None = Field(default=None, description="service API token")
    line_id: str = Field(default="default", description="line id posted to the service")
    lead_s: float = Field(default=0.5, gt=0, le=60, description="a set point is written this "
                          "long before its product reaches the stage [line s]")
    hold_s: float = Field(default=5.0, gt=0, le=3600, description="with no fresh command for "
                          "this long a stage's set points return to the recipe [line s]")
    timeout_s: float = Field(default=2.0, gt=0, le=60,
                             description="one service request's time-out [s]")
    max_in_flight: int = Field(default=16, ge=1, le=1024,
                               description="stage posts in flight at once")
    reconnect_max_s: float = Field(default=5.0, gt=0, le=300,
                                   description="longest wait between reconnection attempts [s]")
    health_host: str = Field(default="127.0.0.1", description="metrics/health bind address")
    health_port: int = Field(default=9464, ge=0, le=65535,
                             description="metrics (/metrics) and health (/healthz) port; 0: off")

    @model_validator(mode="after")
    def _one_service(self) -> GatewaySettings:
        if not self.service_url:
            raise ValueError("the service's HTTP URL is needed (GET /schema; posts too "
                             "unless a gRPC address is given)")
        if not self.opcua_insecure and not (self.opcua_user and self.opcua_password):
            raise ValueError("a secured OPC UA session needs a user and a password "
                             "(KOOPLINE_GATEWAY_OPCUA_USER / _PASSWORD), or opcua_insecure")
        return self
