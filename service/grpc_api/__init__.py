"""gRPC flavour of the control service: ``koopline.proto``, its generated code, the server.

The generated modules live in ``generated/`` (not committed); :func:`codegen.stubs` makes
them on first use when they are missing or stale.
"""
