"""`harvestd bench`: the paper's Table 1 on simulated scene families, all planners side by side.

Each scene's truth (a pick exists, is proven impossible, or is unsettled) comes from
`harvestd.benchmarking.truth`, which shares no code with the planners, and is kept in `--truth-cache`.
Progress goes to stderr, the table to stdout; `--out` receives `table.csv` (one row per planner and
family), `runs.csv` (one row per planner and scene) and `bench.png` (plan- and cycle-time distributions).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from harvestd.config import Config
from harvestd.errors import HarvestdError

PLANNERS = ("ops", "rrtconnect", "aorrtc", "prmstar")


def main(args: argparse.Namespace, config: Config) -> int:
    planners = parse_planners(args.planners)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HarvestdError(f"--out {out}: cannot create the directory: {exc.strerror or exc}") from None
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

    from harvestd.benchmarking.report import format_table, summarize, write_csv, write_plot
    from harvestd.benchmarking.runner import run_bench

    records = run_bench(
        config,
        scenes=args.scenes,
        first_seed=args.seed,
        planners=planners,
        workers=args.workers,
        progress=lambda line: print(line, file=sys.stderr, flush=True),
        truth_cache=truth_cache_directory(args.truth_cache),
    )
    rows = summarize(records, planners)
    write_csv(out / "table.csv", rows)
    write_csv(out / "runs.csv", records)
    write_plot(out / "bench.png", records, planners)
    print(format_table(rows))
    print(f"wrote {out / 'table.csv'}, {out / 'runs.csv'} and {out / 'bench.png'}", file=sys.stderr)
    return 0


def truth_cache_directory(text: str | None) -> Path | None:
    """`--truth-cache`: a directory, 'none', or by default the user's cache directory."""
    if text is None:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        return Path(base) / "harvestd" / "truth"
    return None if text.lower() == "none" else Path(text)


def parse_planners(text: str) -> tuple[str, ...]:
    """`--planners`: comma-separated names from PLANNERS, each at most once, in the order given."""
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    unknown = [name for name in names if name not in PLANNERS]
    if unknown or not names:
        raise HarvestdError(f"--planners: expected a comma-separated list of {', '.join(PLANNERS)}, got {text!r}")
    if len(set(names)) != len(names):
        raise HarvestdError(f"--planners: a planner is named twice in {text!r}")
    return names
