"""Coverage-guided fuzzing of our own parsers with atheris (libFuzzer), seeded from real files:

    python tests/fuzz/atheris_parsers.py TARGET [--seconds 60] [--capture DIR] [--crashes DIR]

TARGET is one of ``tests/fuzz/parsers.py``'s TARGETS (``all`` runs each in turn; ``multi`` fuzzes them all in one
process, the first byte of each input picking the parser). A crash (an exception that is
not ours) stops the run with exit code 1 and leaves the input as ``crash-*`` in ``--crashes``; turn it into a
regression test with the bytes (see ``tests/property/test_parser_fuzz.py``). ``make fuzz`` runs every target for
a minute; CI runs each for a few seconds (``tests/fuzz/test_atheris.py``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _run_one(name: str, seconds: int, capture: Path | None, crashes: Path) -> int:
    """Fuzz one target in this process (atheris.Fuzz never returns)."""
    import atheris

    sys.path.insert(0, str(REPO))
    with atheris.instrument_imports(include=["piv3etl"]):
        from tests.fuzz.parsers import TARGETS, seeds
    from tests.conftest import CORPUS

    corpus = Path(tempfile.mkdtemp(prefix=f"piv3etl-atheris-{name}-"))
    roots = [p for p in (capture, CORPUS) if p]
    names = sorted(TARGETS) if name == "multi" else [name]
    for k, one in enumerate(names):
        for n, data in enumerate(seeds(one, roots, limit=3 if name == "multi" else 6)):
            (corpus / f"seed-{one}-{n}").write_bytes((bytes([k]) if name == "multi" else b"") + data)
    crashes.mkdir(parents=True, exist_ok=True)
    if name == "multi":  # one process for every parser (CI: one start-up): the first byte picks the parser

        def target(data: bytes) -> None:
            if data:
                TARGETS[names[data[0] % len(names)]](data[1:])
    else:
        target = TARGETS[name]
    atheris.Setup(
        [
            sys.argv[0],
            f"-max_total_time={seconds}",
            "-max_len=4194304",
            "-rss_limit_mb=4096",
            f"-artifact_prefix={crashes}/",
            "-print_final_stats=1",
            str(corpus),
        ],
        target,
    )
    atheris.Fuzz()
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("target")
    ap.add_argument("--seconds", type=int, default=60)
    ap.add_argument("--capture", type=Path, help="a sample capture to seed from (piv3etl sample DIR)")
    ap.add_argument("--crashes", type=Path, default=Path("fuzz-crashes"))
    args = ap.parse_args()
    if args.target != "all":
        return _run_one(args.target, args.seconds, args.capture, args.crashes)
    sys.path.insert(0, str(REPO))
    from tests.fuzz.parsers import TARGETS

    worst = 0
    for name in sorted(TARGETS):  # one process per target: atheris.Fuzz exits the process when it is done
        command = [sys.executable, __file__, name, "--seconds", str(args.seconds), "--crashes", str(args.crashes)]
        if args.capture:
            command += ["--capture", str(args.capture)]
        worst = max(worst, subprocess.run(command, env={**os.environ, "PYTHONPATH": str(REPO)}).returncode)
    return worst


if __name__ == "__main__":
    sys.exit(main())
