"""`koopline model ...`: train, evaluate, and manage the bundle registry.

Heavy imports (torch, scikit-learn, matplotlib) stay inside the handlers; the registry
commands never load torch.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["register"]


def _registry(args):
    """--registry, else the settings' (KOOPLINE_MODEL_STORE or the user's data dir); the
    shipped reference bundles are the fallback."""
    from koopline.model_store.registry import SHIPPED_ROOT, Registry

    return Registry(args.registry or args.settings.model_store,
                    shipped=SHIPPED_ROOT if args.settings.shipped_bundles else None)


def _overrides(args) -> dict:
    """SDK settings from --config FILE and --set key=value (values parsed as JSON)."""
    out: dict = {}
    if getattr(args, "config", None):
        p = Path(args.config)
        if not p.is_file():
            raise FileNotFoundError(f"config file {p} does not exist")
        try:
            out.update(json.loads(p.read_text()))
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}: not valid JSON ({e})") from None
    for item in getattr(args, "set", None) or []:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. --set max_epochs=50")
        k, v = item.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    if getattr(args, "epochs", None):
        out["max_epochs"] = args.epochs
    if out:
        from koopline.model_store.sdk import SDKConfig
        from pydantic import ValidationError

        try:
            SDKConfig.model_validate(out)
        except ValidationError as e:
            raise ValueError(f"invalid SDK settings: {e}") from None
    return out


def _cmd_train(args) -> int:
    from koopline.model_store.dataset import load_dataset
    from koopline.model_store.training import train_bundle

    overrides = _overrides(args) if args.kind == "sdk" else {}
    train = load_dataset(args.data, args.schema, check_ranges=not args.no_range_check)
    test = load_dataset(args.test, train.schema) if args.test else None
    res = train_bundle(train, args.out, kind=args.kind, seed=args.seed, overrides=overrides,
                       test=test, version=args.version, preset=args.preset,
                       progress=args.settings.progress)
    print(f"bundle written to {res.bundle_path} ({res.fit_seconds:.1f} s, {res.epochs} epochs)")
    if args.publish:
        reg = _registry(args)
        v = reg.publish(res.bundle_path)
        print(f"published {v} to {reg.root}")
        if args.activate:
            reg.activate(v)
            print(f"active: {v}")
    return 0


def _cmd_train_reference(args) -> int:
    from koopline.model_store.training import train_reference

    versions = train_reference(args.train or args.settings.r2r_data("train"),
                               args.test or args.settings.r2r_data("test"), _registry(args),
                               args.results, _overrides(args), preset=args.preset,
                               progress=args.settings.progress)
    for kind, v in versions.items():
        print(f"{kind}: {v}")
    print(f"active: {versions['sdk']}")
    return 0


def _cmd_evaluate(args) -> int:
    from koopline.model_store.dataset import load_dataset
    from koopline.model_store.evaluate import MODELS, evaluate, plot_predictions, write_report
    from koopline.model_store.training import recipe

    models = [m.strip() for m in args.models.split(",") if m.strip()]
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise ValueError(f"unknown models {unknown}; choose from {', '.join(MODELS)}")
    if args.seeds < 1:
        raise ValueError("--seeds must be ≥ 1")
    train = load_dataset(args.train, args.schema)
    test = load_dataset(args.test, train.schema)
    overrides = recipe(args.preset, _overrides(args))
    keep: dict = {}
    report = evaluate(train, test, models, range(args.seeds), overrides, keep=keep,
                      progress=args.settings.progress)
    extra = {"train": str(args.train), "test": str(args.test), "n_train": len(train),
             "n_test": len(test), "preset": args.preset, "sdk_config": overrides}
    jpath, mpath = write_report(report, args.out, extra=extra, name=args.name)
    png = plot_predictions(test, keep, Path(args.out) / f"{args.name}_fig4.png")
    print(mpath.read_text())
    print(f"wrote {jpath}, {mpath}, {png}")
    return 0


def _cmd_score(args) -> int:
    from koopline.model_store.bundle import Bundle
    from koopline.model_store.dataset import load_dataset
    from koopline.model_store.scoring import score_bundle, score_table

    path = Path(args.bundle)
    bundle = Bundle.open(path) if path.is_dir() else _registry(args).open(args.bundle)
    data = load_dataset(args.data, args.schema or bundle.schema,
                        check_ranges=not args.no_range_check)
    report = score_bundle(bundle, data)
    print(score_table(report))
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {out}")
    return 0


def _cmd_list(args) -> int:
    reg = _registry(args)
    rows = reg.list()
    print(f"registry: {reg.root}" + (f" (fallback: shipped {reg.shipped})" if reg.shipped else ""))
    if not rows:
        print("no bundles")
    for s in rows:
        flag = "*" if s.active else " "
        where = f"shipped  {s.path}" if s.shipped else f"user     {s.path}"
        if s.problem:
            print(f"{flag} {s.version}  BROKEN: {s.problem}  [{where}]")
        else:
            print(f"{flag} {s.version}  {s.kind:<7} {s.line}  {s.created}  [{where}]")
    return 0


def _cmd_show(args) -> int:
    from koopline.model_store.training import describe

    reg = _registry(args)
    version = args.version or reg.active_version()
    if version is None:
        raise ValueError(f"no active bundle in {reg.root}; name a version")
    b = reg.open(version, verify=False)
    print(json.dumps(json.loads(b.manifest.model_dump_json()), indent=2) if args.json else describe(b))
    return 0


def _cmd_verify(args) -> int:
    b = _registry(args).verify(args.version)
    print(f"{b.version}: OK ({len(b.manifest.files)} files, content {b.content_hash[:16]})")
    return 0


def _cmd_activate(args) -> int:
    _registry(args).activate(args.version)
    print(f"active: {args.version}")
    return 0


def _cmd_publish(args) -> int:
    reg = _registry(args)
    v = reg.publish(Path(args.bundle))
    print(f"published {v} to {reg.root}")
    if args.activate:
        reg.activate(v)
        print(f"active: {v}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `koopline model ...` to the top-level parser."""
    p = sub.add_parser("model", help="train, evaluate and manage model bundles")
    msub = p.add_subparsers(dest="model_command", metavar="ACTION", required=True)

    def with_registry(q):
        q.add_argument("--registry", type=Path, default=None,
                       help="the user's bundle registry (default: $KOOPLINE_MODEL_STORE, else "
                       "user_data_dir('koopline')/models; the shipped bundles are the fallback)")
        return q

    def with_sdk_settings(q, default_preset="default"):
        from koopline.model_store.training import PRESETS

        q.add_argument("--preset", choices=sorted(PRESETS), default=default_preset,
                       help=f"training recipe (default: {default_preset}; 'default' = SDKConfig's "
                       "defaults, 'r2r' = the R2R reference settings); the options below go on top")
        q.add_argument("--config", help="JSON file of SDK settings (see model_store.sdk.SDKConfig)")
        q.add_argument("--set", action="append", metavar="KEY=VALUE",
                       help="one SDK setting, e.g. --set latent_dim=20 (repeatable)")
        q.add_argument("--epochs", type=int, help="maximum epochs (early stopping may end sooner)")

    q = with_registry(msub.add_parser("train", help="train a model on a dataset and write a bundle"))
    q.add_argument("--data", required=True, type=Path, help="dataset directory or .parquet/.csv file")
    q.add_argument("--schema", type=Path, help="stage schema JSON (default: schema.json beside the data)")
    q.add_argument("--out", required=True, type=Path, help="bundle directory to create")
    q.add_argument("--kind", choices=["sdk", "linear"], default="sdk")
    q.add_argument("--test", type=Path, help="held-out dataset: its scores go into the manifest")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--version", help="bundle version (default: <kind>-<time>-<hash>)")
    q.add_argument("--publish", action="store_true", help="publish to the registry afterwards")
    q.add_argument("--activate", action="store_true", help="with --publish: make it active")
    q.add_argument("--no-range-check", action="store_true", help="accept values outside physical ranges")
    with_sdk_settings(q)
    q.set_defaults(func=_cmd_train)

    q = with_registry(msub.add_parser(
        "train-reference", help="R2R only: train, publish and activate the reference R2R bundles "
        "(sdk, linear) with preset r2r"))
    q.add_argument("--train", type=Path, help="R2R training campaign (default: "
                   "<datasets>/r2r/train; KOOPLINE_DATASETS, else user_data_dir/datasets)")
    q.add_argument("--test", type=Path, help="R2R test trials (default: <datasets>/r2r/test)")
    q.add_argument("--results", type=Path, default=Path("bench/results"), help="where training.json goes")
    with_sdk_settings(q, default_preset="r2r")
    q.set_defaults(func=_cmd_train_reference)

    q = msub.add_parser("evaluate", help="Table-1 comparison of all models over several seeds")
    q.add_argument("--train", type=Path, required=True, help="training dataset (directory or .parquet/.csv)")
    q.add_argument("--test", type=Path, required=True, help="held-out dataset (directory or .parquet/.csv)")
    q.add_argument("--schema", type=Path)
    q.add_argument("--models", default="sdk,ann,rf,linear,hybrid",
                   help="comma-separated (hybrid: the R2R physics model, R2R only; skipped on other lines)")
    q.add_argument("--seeds", type=int, default=10)
    q.add_argument("--out", type=Path, default=Path("bench/results"))
    q.add_argument("--name", default="prediction", help="report file stem")
    with_sdk_settings(q)
    q.set_defaults(func=_cmd_evaluate)

    q = with_registry(msub.add_parser(
        "score", help="score a bundle on a dataset: RMSE per quality and trial (no retraining)"))
    q.add_argument("bundle", help="bundle directory, or a version in the registry")
    q.add_argument("--data", required=True, type=Path, help="dataset directory or .parquet/.csv file")
    q.add_argument("--schema", type=Path, help="stage schema JSON (default: the bundle's)")
    q.add_argument("--json", type=Path, help="also write the scores as JSON to this file")
    q.add_argument("--no-range-check", action="store_true", help="accept values outside physical ranges")
    q.set_defaults(func=_cmd_score)

    q = with_registry(msub.add_parser("list", help="list published bundles (* = active)"))
    q.set_defaults(func=_cmd_list)
    q = with_registry(msub.add_parser("show", help="describe a bundle (default: the active one)"))
    q.add_argument("version", nargs="?")
    q.add_argument("--json", action="store_true", help="print the manifest")
    q.set_defaults(func=_cmd_show)
    q = with_registry(msub.add_parser("verify", help="check every hash and the weights of a bundle"))
    q.add_argument("version")
    q.set_defaults(func=_cmd_verify)
    q = with_registry(msub.add_parser("activate", help="make a published bundle the active one"))
    q.add_argument("version")
    q.set_defaults(func=_cmd_activate)
    q = with_registry(msub.add_parser("publish", help="publish a bundle directory to the registry"))
    q.add_argument("bundle", type=Path)
    q.add_argument("--activate", action="store_true")
    q.set_defaults(func=_cmd_publish)
