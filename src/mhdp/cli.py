"""The ``mhdp`` command line.

Every error about the user's input is printed as one line, ``mhdp: error:
...``, with exit status 2 and no traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["main", "build_parser"]


def _kv_list(text: str, cast, what: str) -> dict:
    out = {}
    if text is None:
        return out
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise InputError(f"{what}: expected modality=value pairs like v=100,as=80, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = cast(v.strip())
        except ValueError:
            raise InputError(f"{what}: {v.strip()!r} is not a valid value for {k.strip()!r}") from None
    return out


def _resample_arg(text):
    if text is None:
        return None
    if text.strip().lower() == "paper":
        from .data import PAPER_RESAMPLE

        return dict(PAPER_RESAMPLE)
    return _kv_list(text, int, "--resample")


def _alpha_arg(text):
    if text is None:
        return None
    try:
        return float(text)
    except ValueError:
        return _kv_list(text, float, "--alpha0")


def _modalities_arg(text):
    if text is None:
        return None
    mods = [m.strip() for m in text.split(",") if m.strip()]
    if not mods:
        raise InputError("--modalities: name at least one modality")
    return mods


def _load_model(path):
    from .model import MHDP

    return MHDP.load(path)


def _write_json(obj, out):
    text = json.dumps(obj, indent=2)
    if out in (None, "-"):
        print(text)
    else:
        from .util import atomic_write_text

        atomic_write_text(Path(out), text + "\n")


# ---------------------------------------------------------------- commands


def cmd_fit(args):
    from .data import load_dataset
    from .model import MHDP

    weights = _kv_list(args.weights, float, "--weights") or None
    resample = _resample_arg(args.resample)
    alpha0 = _alpha_arg(args.alpha0) if args.alpha0 is not None else 2.0
    ds = load_dataset(args.data, split=args.split)
    model = MHDP(
        n_iter=args.iterations,
        lam=args.lam,
        gamma=args.gamma,
        alpha0=alpha0,
        weights=weights,
        resample=resample,
        resample_hyper=args.resample_hyper,
        random_state=args.seed,
        progress=not args.quiet,
    )
    model.fit(ds)
    model.save(args.output)
    if not args.quiet:
        print(f"fitted {ds.n_objects} objects, {len(ds.modalities)} modalities ({', '.join(ds.modalities)}): "
              f"{model.n_categories_} categories, {model.n_tables_} tables; wrote {args.output}", file=sys.stderr)
    return 0


def _posterior_lines(name, rec, top=3):
    p = rec.posterior
    order = np.argsort(-p)[:top]
    C = p.shape[0] - 1
    parts = [f"{'new' if k == C else k}: {p[k]:.3f}" for k in order]
    return f"{name}: category {rec.argmax if rec.argmax < C else 'new'}  ({', '.join(parts)})  from {','.join(rec.modalities)}"


def cmd_recognize(args):
    from .data import load_objects

    model = _load_model(args.model)
    objs = load_objects(args.objects, dims=model.dims_)
    mods = _modalities_arg(args.modalities)
    out = []
    for name, obs in objs:
        if mods is not None:
            unknown = [m for m in mods if m not in model.dims_]
            if unknown:
                raise InputError(f"--modalities: unknown modality {unknown[0]!r}; the model has {list(model.modalities_)}")
            missing = [m for m in mods if m not in obs]
            if missing:
                raise InputError(f"object {name!r} has no {missing[0]!r} histogram (it has {sorted(obs)})")
            obs = {m: obs[m] for m in mods}
        rec = model.recognize(obs, n_samples=args.samples, random_state=args.seed)
        out.append((name, rec))
    if args.json:
        docs = [{"object": n, "posterior": r.posterior.tolist(), "argmax": r.argmax, "modalities": list(r.modalities)} for n, r in out]
        _write_json(docs[0] if len(docs) == 1 else docs, None)
    else:
        for n, r in out:
            print(_posterior_lines(n, r))
    return 0


def cmd_info(args):
    model = _load_model(args.model)
    info = {
        "n_categories": model.n_categories_,
        "training_argmax": model.training_argmax_.tolist(),
        "training_objects": model.object_ids_,
        "modalities": list(model.modalities_),
        "dims": model.dims_,
        "weights": model.weights_,
        "alpha0": model.alpha0_,
        "resample": model.resample_,
        "lam": model.lam_,
        "gamma": model.gamma_,
        "n_tables": model.n_tables_,
        "category_tables": model.category_tables_.tolist(),
        "objects_per_category": np.bincount(model.training_argmax_, minlength=model.n_categories_).tolist(),
        "final_log_likelihood": float(model.log_likelihood_[-1]),
        "n_iter": len(model.log_likelihood_),
    }
    if args.json:
        _write_json(info, None)
    else:
        print(f"{model.n_categories_} categories over {len(model.object_ids_)} training objects; modalities "
              + ", ".join(f"{m} ({model.dims_[m]} bins)" for m in model.modalities_))
        print(f"lambda {model.lam_:.4g}, gamma {model.gamma_:.4g}, {model.n_tables_} tables, "
              f"final log joint {info['final_log_likelihood']:.1f} after {info['n_iter']} sweeps")
        for k in range(model.n_categories_):
            members = [o for o, a in zip(model.object_ids_, model.training_argmax_) if a == k]
            print(f"  category {k}: {len(members)} objects  {' '.join(members[:12])}{' ...' if len(members) > 12 else ''}")
    return 0


def cmd_demo(args):
    from .experiments import run_demo

    return run_demo(out=args.out, seed=args.seed, quick=args.quick, progress=not args.quiet)


def cmd_plan(args):
    from .active import plan_cli

    return plan_cli(args)


def cmd_evaluate(args):
    from .active import evaluate_cli

    return evaluate_cli(args)


def cmd_reproduce(args):
    from .experiments import reproduce_cli

    return reproduce_cli(args)


# ------------------------------------------------------------------ parser


def build_parser() -> argparse.ArgumentParser:
    from ._version import __version__

    p = argparse.ArgumentParser(
        prog="mhdp",
        description="Multimodal Hierarchical Dirichlet Process: categorisation, recognition and active perception.",
    )
    p.add_argument("--version", action="version", version=f"mhdp {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    f = sub.add_parser("fit", help="fit an MHDP to a dataset and save the model")
    f.add_argument("data", help="dataset directory (generic layout, or the authors' root / training folder)")
    f.add_argument("-o", "--output", required=True, help="model file to write (.npz)")
    f.add_argument("--iterations", type=int, default=200, help="Gibbs sweeps (default 200)")
    f.add_argument("--seed", type=int, default=None, help="random seed")
    f.add_argument("--resample", default=None, help="resample histograms: v=100,as=80,... or 'paper'")
    f.add_argument("--weights", default=None, help="modality weights w^m: v=1,h=2")
    f.add_argument("--alpha0", default=None, help="Dirichlet alpha0: one number or v=2,h=1 (default 2)")
    f.add_argument("--lam", type=float, default=0.1, help="table concentration lambda (default 0.1)")
    f.add_argument("--gamma", type=float, default=1.0, help="category concentration gamma (default 1)")
    f.add_argument("--resample-hyper", action="store_true", help="resample lambda and gamma during sampling")
    f.add_argument("--split", default="training", choices=["training", "test"], help="part of the authors' layout to read")
    f.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
    f.set_defaults(func=cmd_fit)

    r = sub.add_parser("recognize", help="category posterior of new objects")
    r.add_argument("model")
    r.add_argument("objects", nargs="+", metavar="OBJECT", help="files <name>_<modality>.csv, or directories of <modality>.csv")
    r.add_argument("--modalities", default=None, help="use only these modalities: v,ah")
    r.add_argument("--samples", type=int, default=1000, help="posterior samples (default 1000)")
    r.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    r.add_argument("--json", action="store_true", help="print JSON")
    r.set_defaults(func=cmd_recognize)

    i = sub.add_parser("info", help="describe a model file")
    i.add_argument("model")
    i.add_argument("--json", action="store_true", help="print JSON")
    i.set_defaults(func=cmd_info)

    d = sub.add_parser("demo", help="a short Experiment 2 on built-in synthetic data")
    d.add_argument("--out", default="mhdp-demo", help="folder for figures and results (default ./mhdp-demo)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--quick", action="store_true", help="an even shorter run")
    d.add_argument("-q", "--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)

    from .active import add_cli_commands
    from .experiments import add_reproduce_command

    add_cli_commands(sub, cmd_plan, cmd_evaluate)
    add_reproduce_command(sub, cmd_reproduce)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"mhdp: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mhdp: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
