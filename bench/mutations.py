"""`python -m bench.mutations`: the suite as evidence. Each named mutation breaks one rule the
reports rest on (pick the worst candidate, drop an episode, ignore the envelope, read no
episodes, ...) in a copy of the repository, and the tests that guard that rule are run on
the copy: a mutation no test notices is a hole in the suite.

A mutation is a text replacement in one file, applied to a temporary copy (never to the
working tree); the unmutated copy passes the same tests first, so a failure is the
mutation's. `make bench` runs it after the benches and writes its table into
docs/benchmarks.md, section "8. Mutation check" (replaced there, the rest of the file kept).
tests/test_mutations.py checks, in the suite, that every mutation still applies to the code
as it is (its text is found exactly once).
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs" / "benchmarks.md"
BEGIN, END = "<!-- bench.mutations -->", "<!-- /bench.mutations -->"


@dataclass(frozen=True)
class Mutation:
    name: str
    what: str  # the rule broken, in words
    path: str  # the file mutated, from the repository's root
    old: str  # text found exactly once in it
    new: str
    tests: tuple[str, ...]  # pytest node ids or files: the tests that must notice


MUTATIONS = (
    Mutation("pick-the-worst-controller", "select's controller and adapter: the lowest validation rate, not the highest",
             "learning/selection.py", "        if best is None or r > rates[best]:",
             "        if best is None or r < rates[best]:", ("tests/test_choices.py",)),
    Mutation("ties-to-the-last", "select: a tie goes to the last candidate listed, not the first",
             "learning/selection.py", "        if best is None or r > rates[best]:",
             "        if best is None or r >= rates[best]:", ("tests/test_choices.py",)),
    Mutation("dagger-tie-to-more-iterations", "lfd's controller-best: a tie on rate goes to more DAgger iterations",
             "learning/selection.py", 'if (s["rate"], -s["iter"], -s["seed"]) > (b["rate"], -b["iter"], -b["seed"]):',
             'if (s["rate"], s["iter"], -s["seed"]) > (b["rate"], b["iter"], -b["seed"]):', ("tests/test_choices.py",)),
    Mutation("adapter-largest-error", "adapt's adapter-best: the net with the highest test MSE",
             "learning/selection.py", "    return min(errors, key=lambda h: (errors[h], h))",
             "    return max(errors, key=lambda h: (errors[h], h))", ("tests/test_choices.py",)),
    Mutation("mapper-method-max-to-min", "migrate: the mapper method with the lowest validation rate",
             "learning/selection.py", "    top = max(rates.values())", "    top = min(rates.values())",
             ("tests/test_choices.py",)),
    Mutation("mapper-size-tie-to-higher-error", "migrate: within a method, a tie goes to the higher held-out error",
             "learning/selection.py", "        key = (r, -(errors.get(h) or 0.0))\n        if best is None or key > (rates[best], -(errors.get(best) or 0.0)):",
             "        key = (r, errors.get(h) or 0.0)\n        if best is None or key > (rates[best], errors.get(best) or 0.0):",
             ("tests/test_choices.py",)),
    Mutation("mapper-method-by-list-order", "migrate: the first method listed, whatever the rates",
             "learning/selection.py", "    return sizes, best_mapper_method({m: rates[f\"{m}-{sizes[m]}\"] for m in sizes})",
             "    return sizes, next(iter(sizes))", ("tests/test_choices.py",)),
    Mutation("mapper-ships-only-if-better", "migrate: a learned mapper that ties the modelled one does not ship",
             "learning/selection.py", "    return learned_rate >= modelled_rate", "    return learned_rate > modelled_rate",
             ("tests/test_choices.py",)),
    Mutation("select-ignores-the-rates", "select ships the first controller listed, whatever the rates",
             "experiments/select.py", '    best_c = highest_rate({c: val_c[Path(c).name]["rate"] for c in cfg.controllers})',
             "    best_c = cfg.controllers[0]", ("tests/test_choices.py",)),
    Mutation("ignore-the-envelope", "a learned controller's input envelope is read as none",
             "services/learned.py", "    if env is None:\n        return {}\n", "    return {}\n",
             ("tests/test_envelope.py",)),
    Mutation("envelope-from-the-top-only", "envelope: the range's low end is measured as its high end",
             "learning/selection.py", "return np.quantile(X, 1.0 - quantile, axis=0), np.quantile(X, quantile, axis=0)",
             "return np.quantile(X, quantile, axis=0), np.quantile(X, quantile, axis=0)",
             ("tests/test_choices.py", "tests/test_envelope.py::test_envelope_command_measures_on_validation_and_holds_the_inputs_elsewhere")),
    Mutation("drop-an-episode", "the launcher loses the second episode_end of a run",
             "robograft/launcher.py", '            if ev["event"] == "episode_end":\n                results.append(ev["data"])',
             '            if ev["event"] == "episode_end":\n                results.append(ev["data"]) if ev["data"]["episode"] != 1 else None',
             ("tests/test_events.py",)),
    Mutation("episode-count-unchecked", "the launcher returns a run short of episodes as if it were whole",
             "robograft/launcher.py", "                if len(results) != ended or (expect is not None and ended != expect):",
             "                if False:", ("tests/test_events.py",)),
    Mutation("read-no-episodes", "the MCAP reader returns no episodes (the pairing loops run over nothing)",
             "learning/datasets.py", '    """Every episode of one MCAP recording with its matched pairs, in episode order.',
             '    return []\n    """Every episode of one MCAP recording with its matched pairs, in episode order.',
             ("tests/test_lfd.py::test_reader_matches_by_episode_and_tick_not_by_arrival",)),
    Mutation("pair-over-the-shorter", "adapt_memory's paired comparison zips two runs of unequal length",
             "experiments/beyond/adapt_memory.py", "    if len(a) != len(b):\n", "    if False:\n",
             ("tests/test_adapter_memory.py::test_paired_comparison_counts_discordant_episodes",)),
    Mutation("pioneer-faster-than-itself", "the Pioneer's mapper lets v reach 1.5 m/s (inside the wire's +-2, "
             "beyond the robot's 0.75)", "services/action_mapper.py", "    max_v: float = 0.75", "    max_v: float = 1.5",
             ("tests/test_core_fuzz.py",)),
    Mutation("recorder-counts-every-key", "the recorder keeps a counter for every key it hears, made-up ones too",
             "services/recorder.py", "            svc.received[svc._counted(svc.received, k)] += 1  # made-up keys: one entry past KEYS\n            try:",
             "            svc.received[k] += 1\n            try:", ("tests/test_hostile.py",)),
    Mutation("keep-every-rejected-sample", "every service keeps each sample it rejects (a leak of the flood)",
             "services/runtime.py", "    def _reject(self, ks: str, s, reason: str) -> None:\n",
             "    def _reject(self, ks: str, s, reason: str) -> None:\n        self.__dict__.setdefault('_kept', []).append(s.payload.to_bytes())\n",
             ("tests/test_hostile.py",)),
    Mutation("router-lets-anyone-command", "a secure router lets every user put rg/<robot>/cmd",
             "robograft/access.py", "            who[rid] = others(owners)\n",
             '            who[rid] = [] if topic == "cmd" else others(owners)\n',
             ("tests/test_access.py::test_secure_stack_keeps_strangers_out_and_each_service_to_its_job",)),
)


def copy_repo(dst: Path) -> Path:
    """The repository's files (tracked and new, not ignored) under dst."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True,
                           check=True).stdout.decode().split("\0")
    for f in filter(None, files):
        src = ROOT / f
        if src.is_file():
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / f)
    return dst


def apply(m: Mutation, root: Path) -> None:
    p = root / m.path
    text = p.read_text()
    n = text.count(m.old)
    if n != 1:
        raise ValueError(f"mutation {m.name}: its text is in {m.path} {n} times, not once: update bench/mutations.py")
    p.write_text(text.replace(m.old, m.new))


def run_tests(root: Path, tests, timeout: float = 600) -> tuple[int, list[str], float]:
    """pytest on `tests` in the copy at `root`: (return code, the tests that failed, seconds)."""
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env.update(PYTHONPATH=str(root), PYTHONDONTWRITEBYTECODE="1", OMP_NUM_THREADS="1")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rfE", "-p", "no:cacheprovider", "-o", "addopts=",
                        *tests], cwd=root, env=env, capture_output=True, text=True, timeout=timeout)
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", r.stdout, re.M)
    return r.returncode, failed, time.monotonic() - t0


def imported_from(root: Path, module: str) -> str:
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.run([sys.executable, "-c", f"import {module}; print({module}.__file__)"], cwd=root, env=env,
                          capture_output=True, text=True, check=True).stdout.strip()


def check(mutations=MUTATIONS, progress: bool = True) -> dict:
    """The unmutated copy's run of every guarding test, then each mutation's: caught when
    its tests fail (pytest's code 1), survived when they pass, an error otherwise."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="robograft-mutations-") as tmp:
        base = copy_repo(Path(tmp) / "base")
        for mod in sorted({m.path.removesuffix(".py").replace("/", ".") for m in mutations}):
            where = imported_from(base, mod)
            if not where.startswith(str(base)):
                raise RuntimeError(f"{mod} imports from {where}, not from the copy: a mutation would not be seen")
        tests = sorted({t for m in mutations for t in m.tests})
        rc, failed, secs = run_tests(base, tests)
        baseline = {"returncode": rc, "seconds": round(secs, 1), "tests": tests}
        if rc != 0:
            raise RuntimeError(f"the unmutated copy fails its guarding tests (pytest exit {rc}: {failed}): fix that first")
        for i, m in enumerate(mutations):
            work = Path(tmp) / f"m{i}"
            shutil.copytree(base, work, symlinks=True)
            apply(m, work)
            rc, failed, secs = run_tests(work, m.tests)
            verdict = "caught" if rc == 1 and failed else "survived" if rc == 0 else f"error (pytest exit {rc})"
            rows.append({"name": m.name, "what": m.what, "path": m.path, "tests": list(m.tests), "verdict": verdict,
                         "failed": failed, "seconds": round(secs, 1)})
            if progress:
                print(f"mutation {m.name:<34} {verdict:<8} {len(failed)} failed, first {failed[:1]} ({secs:.1f} s)",
                      file=sys.stderr)
            shutil.rmtree(work)
    return {"baseline": baseline, "rows": rows, "created": time.strftime("%Y-%m-%d %H:%M:%S"),
            "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                     text=True).stdout.strip()}


def render(res: dict) -> str:
    rows = res["rows"]
    caught = sum(r["verdict"] == "caught" for r in rows)
    L = [BEGIN, "## 8. Mutation check: which test notices a broken rule", "",
         f"{caught} of {len(rows)} named mutations caught (`python -m bench.mutations`, {res['created']}, commit "
         f"{res['commit']}; bench/mutations.py). Each is applied to a copy of the repository and its guarding tests "
         f"run there; the unmutated copy passed them all first ({res['baseline']['seconds']} s).", "",
         "| mutation | the rule broken | file | verdict | tests that failed | s |", "|---|---|---|---|---|---|"]
    for r in rows:
        shown = ", ".join(f"`{t.removeprefix('tests/')}`" for t in r["failed"][:3])
        more = f" and {len(r['failed']) - 3} more" if len(r["failed"]) > 3 else ""
        L.append(f"| `{r['name']}` | {r['what']} | `{r['path']}` | {r['verdict']} | "
                 f"{(shown + more) if r['failed'] else '-'} | {r['seconds']} |")
    L += ["", END]
    return "\n".join(L) + "\n"


def write_section(md: str, path: Path = DOCS, begin: str = BEGIN, end: str = END) -> None:
    """Put the section (`md`, from `begin` to `end`) in `path`, replacing an earlier one; the rest
    of the file is kept."""
    text = path.read_text() if path.exists() else ""
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        tail = rest.split(end, 1)[1].lstrip("\n")
        text = head + md + ("\n" + tail if tail else "")
    else:
        text = text.rstrip("\n") + "\n\n" + md
    path.write_text(text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.mutations", description=__doc__.split("\n")[0])
    p.add_argument("--out", default=str(DOCS), help="markdown file whose section 8 it writes (default docs/benchmarks.md); "
                                                   "'-' prints it instead")
    p.add_argument("--only", default="", help="comma-separated mutation names (default: all)")
    args = p.parse_args(argv)
    chosen = [m for m in MUTATIONS if not args.only or m.name in args.only.split(",")]
    unknown = set(filter(None, args.only.split(","))) - {m.name for m in MUTATIONS}
    if unknown:
        p.error(f"--only: no mutation named {', '.join(sorted(unknown))} (they are: {', '.join(m.name for m in MUTATIONS)})")
    res = check(chosen)
    md = render(res)
    if args.out == "-":
        print(md)
    else:
        write_section(md, Path(args.out))
        print(f"mutations: section 8 of {args.out}", file=sys.stderr)
    return 0 if all(r["verdict"] == "caught" for r in res["rows"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
