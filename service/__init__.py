"""The online side: feed-forward OCP and solvers, product state stores, HTTP and gRPC APIs,
metrics, settings, CLI.  Never imports torch."""
