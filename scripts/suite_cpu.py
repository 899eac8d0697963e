"""CPU seconds of the test suite per file -> docs/benchmarks/suite.json.

Reads the JSON lines tests/conftest.py appends when ``JAXSPARK_TEST_CPU_LOG`` is set (one per
test: CPU seconds of the pytest process plus the child processes it waited for, and wall
seconds) and sums them per file. CPU time is what a test costs on an idle machine whatever the
machine does meanwhile; the default suite's target is <= 10 min wall on 2 cores (2 xdist
workers), i.e. about 9 min of CPU in all with some margin.

    JAXSPARK_TEST_CPU_LOG=/tmp/cpu.jsonl pytest      # or per file: pytest tests/test_x.py -n 0
    python scripts/suite_cpu.py /tmp/cpu.jsonl [--label after] [--merge]
"""

from __future__ import annotations

import collections
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench as B  # noqa: E402


def per_file(lines) -> dict:
    """{file: {"cpu_s", "wall_s", "tests", "slowest": [(test, cpu_s) x 3]}}, last record per test."""
    last = {}
    for ln in lines:
        ln = ln.strip()
        if ln:
            rec = json.loads(ln)
            last[rec["test"]] = rec
    files = collections.defaultdict(list)
    for rec in last.values():
        files[rec["test"].split("::")[0]].append(rec)
    out = {}
    for f, recs in sorted(files.items()):
        recs.sort(key=lambda r: -r["cpu_s"])
        out[f] = {"cpu_s": round(sum(r["cpu_s"] for r in recs), 1),
                  "wall_s": round(sum(r["wall_s"] for r in recs), 1), "tests": len(recs),
                  "slowest": [[r["test"].split("::", 1)[1], r["cpu_s"]] for r in recs[:3]]}
    return out


def main(argv=None) -> int:
    ap = B.parser(__doc__, B.bench_path("suite.json"))
    ap.add_argument("log", help="JSON lines written through JAXSPARK_TEST_CPU_LOG")
    ap.add_argument("--label", default="measured", help="name of this measurement in the JSON")
    ap.add_argument("--merge", action="store_true", help="keep the --out file's other labels")
    args = ap.parse_args(argv)
    with open(args.log) as f:
        files = per_file(f)
    rec = B.load_json(args.out) if args.merge else {}
    runs = dict(rec.get("runs", {}))
    runs[args.label] = {"files": files, "total_cpu_s": round(sum(v["cpu_s"] for v in files.values()), 1)}
    B.write_json(args.out, {"benchmark": "test CPU seconds per file (scripts/suite_cpu.py)",
                            "note": ("cpu_s: user + system seconds of the pytest process and its "
                                     "waited-for children, setup + call + teardown, summed per "
                                     "file (collection and imports not included); wall_s "
                                     "depends on the machine's load"),
                            "runs": runs})
    for f, v in files.items():
        print(f"{v['cpu_s']:8.1f} s  {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
