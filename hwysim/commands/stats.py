"""`hwysim stats DIR`: the paper's Table 1 for a collected dataset."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("stats", help="print the paper's Table 1 rows for a dataset")
    p.add_argument("dir", help="dataset directory")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--verify", action="store_true", help="also check every file's checksum")
    p.set_defaults(run=run)


def run(args) -> int:
    from hwysim.dataset.reader import Dataset  # lazy: numba loads only when the command runs
    from hwysim.dataset.stats import dataset_stats, format_table

    stats = dataset_stats(Dataset(args.dir, verify=args.verify))
    print(json.dumps(stats, sort_keys=True) if args.json else format_table(stats))
    return 0
