"""`koopline` command line: one entry point, one sub-command group per area.

Each area registers its own sub-commands (``simulator.cli``, ``model_store.cli``,
``service.cli``); heavy libraries (torch, casadi, fastapi) are imported only inside the
handler that needs them, so ``koopline serve`` never loads torch.
"""

from __future__ import annotations

import argparse
import logging
import sys


class CliError(Exception):
    """A user error on the command line: printed as one clear line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    import koopline.demo as koopline_demo
    import koopline.shadow as koopline_shadow
    from koopline.bench import cli as bench_cli
    from koopline.gateway import cli as gateway_cli
    from koopline.model_store import cli as model_cli
    from koopline.model_store import line_cli
    from koopline.service import cli as service_cli
    from koopline.simulator import cli as sim_cli

    p = argparse.ArgumentParser(
        prog="koopline",
        description="Feed-forward quality control for multistage manufacturing lines.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    sim_group = sim_cli.register(sub)
    model_cli.register(sub)
    line_cli.register(sub)
    service_cli.register(sub)
    gateway_cli.register(sub)
    bench_cli.register(sub, sim_group)
    koopline_demo.register(sub)
    koopline_shadow.register(sub)
    return p


def edge_settings():
    """The offline/client settings of this process, after refusing unknown ``KOOPLINE_*``
    variables (known: every field of every koopline settings class)."""
    from pydantic import ValidationError

    from koopline.model_store.schema import validation_summary
    from koopline.model_store.settings import KooplineSettings, check_environment
    from koopline.service.settings import ServiceSettings

    check_environment((KooplineSettings, ServiceSettings))
    try:
        return KooplineSettings()
    except ValidationError as e:
        raise CliError(f"invalid KOOPLINE_* settings: {validation_summary(e)}") from None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not args.verbose:  # one line per HTTP request drowns the progress bars
        logging.getLogger("httpx").setLevel(logging.WARNING)
    try:
        args.settings = edge_settings()
        rc = args.func(args)
    except (CliError, ValueError, FileNotFoundError) as e:
        # ValueError covers SchemaError, BundleError and friends: messages meant for people.
        print(f"koopline: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
