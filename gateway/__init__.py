"""The koopline gateway: a PLC (OPC UA) on one side, the koopline service on the other.

``koopline gateway --opcua URL --map tags.toml --service URL`` subscribes to the stage
events the tag map names, posts each product's stage measurements as it passes, and writes
the answered set points back to the PLC just before that product reaches each stage.  It
knows the line only through the tag map and the service's ``GET /schema``; see README.md.
"""
