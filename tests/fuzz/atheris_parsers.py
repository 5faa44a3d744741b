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
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
_RESPAWNED = "PIV3ETL_FUZZ_RESPAWNED"


def _peak_is_inherited() -> bool:
    """True when this process's peak RSS is its parent's, not its own.

    libFuzzer's ``-rss_limit_mb`` compares the *peak* RSS (``getrusage``) with the limit, and Linux carries the
    peak across fork + exec: a harness started by a pytest worker that once held 4.3 GB reported "out-of-memory"
    on its first input while using 90 MB. A grandchild starts from its own parent's peak, so respawning once from
    this still-small process gives libFuzzer a peak that is the harness's own.
    """
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024
    with open("/proc/self/status") as status:
        now_mb = next(int(line.split()[1]) for line in status if line.startswith("VmRSS:")) // 1024
    return peak_mb > now_mb + 256


def _run_one(name: str, seconds: int, capture: Path | None, crashes: Path, rss_limit_mb: int) -> int:
    """Fuzz one target in this process (atheris.Fuzz never returns)."""
    if _peak_is_inherited() and not os.environ.get(_RESPAWNED):
        return subprocess.run([sys.executable, *sys.argv], env={**os.environ, _RESPAWNED: "1"}).returncode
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
            f"-rss_limit_mb={rss_limit_mb}",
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
    ap.add_argument("--rss-limit-mb", type=int, default=4096, help="an input that takes more memory is a crash")
    args = ap.parse_args()
    if args.target != "all":
        return _run_one(args.target, args.seconds, args.capture, args.crashes, args.rss_limit_mb)
    sys.path.insert(0, str(REPO))
    from tests.fuzz.parsers import TARGETS

    worst = 0
    for name in sorted(TARGETS):  # one process per target: atheris.Fuzz exits the process when it is done
        command = [sys.executable, __file__, name, "--seconds", str(args.seconds), "--crashes", str(args.crashes)]
        command += ["--rss-limit-mb", str(args.rss_limit_mb)]
        if args.capture:
            command += ["--capture", str(args.capture)]
        worst = max(worst, subprocess.run(command, env={**os.environ, "PYTHONPATH": str(REPO)}).returncode)
    return worst


if __name__ == "__main__":
    sys.exit(main())
