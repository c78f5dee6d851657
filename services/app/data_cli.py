"""``saavn data make`` / ``saavn data check``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from saavn_common.errors import UserError
from saavn_common.data.generate.presets import PRESETS  # the one list of data presets


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="generate or check SoundSpaces-layout data")
    dsub = p.add_subparsers(dest="data_command", metavar="ACTION")
    dsub.required = True

    m = dsub.add_parser("make", help="procedurally generate a data root in the SoundSpaces 1.0 layout")
    m.add_argument("--preset", required=True, choices=PRESETS)
    m.add_argument("--out", required=True, type=Path, help="data root to write (resumable)")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--rirs", choices=("full", "lazy"), default="full",
                   help="full: write every RIR now; lazy: synthesise on first use (large presets)")
    m.add_argument("--no-progress", action="store_true", help="no progress bars")
    m.set_defaults(func=_make)

    r = dsub.add_parser("rirs", help="precompute a lazy tree's RIRs, in shards that processes or hosts run together")
    r.add_argument("--data-root", required=True, type=Path, help="a tree made with `saavn data make --rirs lazy`")
    r.add_argument("--dataset", required=True, choices=("replica", "mp3d"))
    r.add_argument("--shard", default="0/1", help="I/N: this process does batches k with k %% N == I (default 0/1)")
    r.add_argument("--workers", type=int, default=1, help="processes for this shard (default 1)")
    r.add_argument("--scenes", default=None, help="only these scenes: train, val, test (the split's scenes) or "
                   "names separated by commas (default: every scene)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=_rirs)

    c = dsub.add_parser("check", help="validate a data root (real or generated)")
    c.add_argument("--data-root", required=True, type=Path)
    c.add_argument("--dataset", required=True, choices=("replica", "mp3d"))
    c.add_argument("--rir-sample", type=int, default=64, help="RIR files to open and check per scene")
    c.add_argument("--json", action="store_true", help="print the summary as JSON")
    c.set_defaults(func=_check)


def _make(args: argparse.Namespace) -> int:
    from saavn_common.data.generate.make import make_dataset

    manifest = make_dataset(args.preset, args.out, seed=args.seed, rirs=args.rirs, progress=not args.no_progress)
    counts = manifest.get("counts", {})
    print(f"wrote {args.out} (preset {args.preset}, seed {args.seed}): "
          + ", ".join(f"{k}={v}" for k, v in counts.items() if not isinstance(v, dict)))
    return 0


def _rirs(args: argparse.Namespace) -> int:
    from saavn_common.data.generate.shards import fill_shard, parse_shard

    if args.workers < 1:
        raise UserError("--workers must be >= 1")
    shard = parse_shard(args.shard)
    if not args.data_root.is_dir():
        raise UserError(f"--data-root {args.data_root}: not a directory")
    st = fill_shard(args.data_root, args.dataset, shard, workers=args.workers, progress=not args.no_progress,
                    scenes=args.scenes)
    print(f"shard {st['shard']}: {st['done']}/{st['total']} source batches on disk ({st['computed']} computed now, "
          f"{st['seconds']} s); tree {'complete' if st['complete'] else 'not complete yet'}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from saavn_common.data.check import check_tree

    if args.rir_sample < 0:
        raise UserError("--rir-sample must be >= 0")
    rep = check_tree(args.data_root, args.dataset, rir_sample=args.rir_sample)
    if args.json:
        print(json.dumps({"summary": rep.summary, "problems": rep.problems}, indent=2, default=str))
    else:
        for k, v in rep.summary.items():
            print(f"{k:>12}: {v}")
        for line in rep.problems:
            print(line, file=sys.stderr)
        print(f"{'result':>12}: {'OK' if not rep.problems else f'{len(rep.problems)} problem(s)'}")
    return 1 if rep.problems else 0
