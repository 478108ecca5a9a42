"""Helpers of the gateway tests (imported as ``gatewaykit``): the short scenario and an
OPC UA reader with the gateway's credentials."""

from __future__ import annotations

import asyncio
from pathlib import Path

from koopline.bench.opcua_loop import USER, Secrets

ROOT = Path(__file__).resolve().parents[2]

#: trial 1's initial operating point with its Γ1 step moved to 5 s (no calibration needed)
QUICK = {"name": "quick-step", "duration_s": 400.0, "description": "Gamma1 step of 12.3 K at 5 s",
         "initial": {"line_speed": 0.1, "tension_sp": [30.0, 23.756498501339852,
                                                       22.715914918229828],
                     "chamber_sp": [50.0, 50.0, 50.0]},
         "changes": [{"channel": "Gamma1_dist", "at_s": 5.0, "value": 12.29, "ramp_s": 0.0}]}


def opcua_read(url: str, secrets_: Secrets, ids: list[str], certs: Path, *,
               user: str | None = USER, password: str | None = None, secure: bool = True):
    """Values of string node ids (in the PLC's namespace) read by a fresh client."""
    from asyncua import Client, ua
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
    from koopline.gateway.gateway import _client_certificate

    async def go():
        c = Client(url, timeout=10)
        c.application_uri = "urn:koopline:gateway"
        if secure:
            cert, key = await asyncio.to_thread(_client_certificate, certs)
            await c.set_security(SecurityPolicyBasic256Sha256, str(cert), str(key),
                                 mode=ua.MessageSecurityMode.SignAndEncrypt)
        if user:
            c.set_user(user)
            c.set_password(password if password is not None
                           else secrets_.password_file.read_text())
        async with c:
            idx = await c.get_namespace_index("urn:koopline:sim-plc")
            return await c.read_values([c.get_node(ua.NodeId.from_string(f"ns={idx};s={i}"))
                                        for i in ids])

    return asyncio.run(go())
