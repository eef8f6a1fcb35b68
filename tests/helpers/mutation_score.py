"""The score table of a ``tests/mutation.sh`` run (mutmut 3's per-file ``.meta`` results).

    python tests/helpers/mutation_score.py [WORK_DIR]   # default /tmp/zflock-mutation

Killed = the tests failed (or timed out) on the mutant. Mutants written down as equivalent in
``tests/helpers/mutation_equivalent.txt`` (one name a line, ``#`` and the reason after it) leave
the denominator. zflock/protocol.py is scored on its decoder (decode, the _check_*s, Intake,
_tag); its other functions (encode, decoder, json_schema) are listed apart.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

from mutmut.stats import status_by_exit_code

MODULES = ["zflock.agent.control", "zflock.agent.bounds", "zflock.protocol", "zflock.world.goals", "zflock.keys"]
DECODER = ("x_decode__", "x__check_", "xǁIntakeǁ", "x__tag__")
KILLED = {"killed", "timeout", "segfault"}


EQUIVALENT = Path(__file__).with_name("mutation_equivalent.txt")


def equivalents(path: Path = EQUIVALENT) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        name, _, why = line.partition("#")
        if name.strip():
            out[name.strip()] = why.strip()
    return out


def results(work: Path) -> dict[str, str]:
    """mutant name -> status: ``status.tsv`` of earlier runs (if any), overridden by what the last run checked.

    ``mutmut run NAMES`` (re-checking survivors after new tests) marks every other mutant "not
    checked" again; ``--save`` keeps the merged statuses in ``status.tsv`` for the next re-check.
    """
    out = {}
    saved = work / "status.tsv"
    if saved.exists():
        out.update(line.split("\t") for line in saved.read_text().splitlines() if line)
    for meta in sorted((work / "mutants").rglob("*.py.meta")):
        data = json.loads(meta.read_text())
        for name, code in data["exit_code_by_key"].items():
            status = status_by_exit_code[code]
            if status != "not checked" or name not in out:
                out[name] = status
    return out


def group(name: str) -> str:
    module = name.split(".x", 1)[0]
    if "x_payload_limit__" in name:  # the payload-size checks another engineer is adding (their tests are in their files)
        return "zflock.protocol payload_limit (in progress elsewhere, not scored)"
    if module == "zflock.protocol" and not any(tag in name for tag in DECODER):
        return "zflock.protocol (encode, decoder, json_schema)"
    return module


def table(work: Path) -> str:
    res = results(work)
    eq = equivalents()
    by_group: dict[str, Counter] = {}
    for name, status in res.items():
        c = by_group.setdefault(group(name), Counter())
        c["mutants"] += 1
        if name in eq:
            c["equivalent"] += 1
        elif status in KILLED:
            c["killed"] += 1
        else:
            c[status] += 1
    head = "| module | mutants | killed | equivalent | survived | no tests | not checked | score |\n|---|---:|---:|---:|---:|---:|---:|---:|"
    rows = [head]
    total = Counter()
    order = [*MODULES, "zflock.protocol (encode, decoder, json_schema)"]
    for g in sorted(by_group, key=lambda g: order.index(g) if g in order else 99):
        c = by_group[g]
        if "not scored" not in g:
            total.update(c)
        rows.append(_row(g, c))
    rows.append(_row("**all scored**", total))
    left = [n for n, s in sorted(res.items()) if n not in eq and s not in KILLED and "not scored" not in group(n)]
    if left:
        rows.append("\nNot killed and not written down as equivalent:\n" + "\n".join(f"- `{n}`: {res[n]}" for n in left))
    return "\n".join(rows)


def _row(name: str, c: Counter) -> str:
    scored = c["mutants"] - c["equivalent"]
    score = f"{100 * c['killed'] / scored:.1f} %" if scored else "-"
    return (f"| {name} | {c['mutants']} | {c['killed']} | {c['equivalent']} | {c['survived']} | {c['no tests']} | {c['not checked']} | {score} |")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--save"]
    work = Path(args[0] if args else "/tmp/zflock-mutation")
    print(table(work))
    if "--save" in sys.argv:
        (work / "status.tsv").write_text("".join(f"{n}\t{s}\n" for n, s in sorted(results(work).items())))
