"""robograft: move a robot's controller onto another body.

  robograft up pioneer        start a stack (separate processes around an embedded router)
  robograft eval ...          seeded episodes -> success rates with 95 % intervals
  robograft ps                the live services of a running stack
  robograft demo              the main job as it stands, recorded to .mcap and .rrd
  robograft swap SERVICE      hot-swap a service of a running stack (adapter, controller, action_mapper)
  robograft models, scenarios what ships: trained models, scenario sets
  robograft runs              past runs' recordings with their sizes (--clean removes them)
  robograft router            a standalone router; `up ROBOT --connect EP --only ...` runs part of a stack against it
  robograft compose ROBOT     docker-compose.yml for a stack (one container per service plus a router)
  robograft replay FILE.mcap  republish a recording, timed or tick by tick

The thesis's procedures (experiments/, found through entry points):
  demos, lfd                  chapter 3: demonstrations, learning from demonstration
  calibrate, adapt            chapter 4: calibration, learned input adapters
  explore, migrate            chapter 5: exploration, learned action mappers, the whole migration
"""
from __future__ import annotations

import argparse
import difflib
import json
import os
import sys
from pathlib import Path

from bus_schema import DEFAULT_ENDPOINT
from robograft import catalog, control, runs
from robograft.errors import check_run_args, explain
from robograft.evaluation import disturbance_note, format_table, summarise
from robograft.options import positive_float, positive_int, show_defaults
from robograft.runspec import RunSpec

INTERRUPTED = 130  # the shell's code for a command stopped by Ctrl-C (128 + SIGINT)
_STOPPED_BY: list[int] = []  # the signal that stopped the command, when one did


def _progress(total: int, desc: str):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="ep", file=sys.stderr, leave=False, dynamic_ncols=True)


def _scenario_count(name: str) -> int:
    from sim import scenario
    return len(scenario.load(name))


def run_stack(spec: RunSpec, on_episode=None) -> tuple[list[dict], dict]:
    from robograft.launcher import RecordingIncomplete, Stack
    params = {"episodes": spec.episodes, "scenarios": spec.scenarios, "mode": spec.mode,
              "behaviour": spec.behaviour, "policy": spec.controller}
    if spec.adapter:  # a stack derived from a body takes its adapter as {adapter}
        params["adapter"] = spec.adapter
    connect = spec.connect
    # With --connect there is no embedded router: --listen is where the part's peers listen.
    st = Stack(spec.stack, endpoint=(None if connect else spec.listen) or DEFAULT_ENDPOINT, params=params,
               rerun=spec.rerun, record=spec.record, run_dir=spec.run_dir, extra_args=spec.extra_args,
               session_mode=spec.session, connect=connect, only=spec.only,
               peer_listen=spec.listen if connect else None, secure=spec.secure, insecure=spec.insecure,
               router_access=spec.access, tls=spec.tls)
    total = _scenario_count(spec.scenarios) * spec.episodes
    paths = {}
    results = []
    run_file = bar = stop_error = None
    ran = False
    try:
        run_file = runs.register_or_warn(st, command=spec.cmd)
        st.start()
        if st.secure and st.access_dir is not None:  # where the run's credentials went, said once
            print(f"secure: the run's credentials are in {st.access_dir}/ (mode 0600); an observer reads the bus with "
                  f"{st.access_dir}/observer.json5 (zenoh.Config.from_file)", file=sys.stderr)
        if "simulator" in st.only:
            bar = _progress(total, f"{st.robot} {spec.mode}")

            def each(d):
                results.append(d)
                bar.update(1)
                if on_episode:
                    on_episode(d, bar)
            st.run_episodes(each, timeout=spec.run_timeout)
            bar.close()
        else:  # the part of the stack on another host runs the episodes
            from robograft import hosts
            print(hosts.describe_end(st, hosts.serve_until_run_end(st, timeout=spec.run_timeout)),
                  file=sys.stderr)
        ran = True
    except KeyboardInterrupt:
        # The run's last event (and so its recording) says it was cut short.
        st.interrupted = f"run interrupted: {{episodes}} of {total} episode(s)"
        if bar is not None:
            bar.close()
        print(f"\nCtrl-C after {len(results)} of {total} episode(s): stopping the stack", file=sys.stderr)
        ran = True
    finally:
        with runs.stopping():
            try:
                paths = st.stop()
            except RecordingIncomplete as e:  # the run failed: its table is shown all the same, then this
                paths, stop_error = dict(e.paths), e
                if not ran:  # another error is on its way out: say this one too
                    print(f"robograft: error: {e}", file=sys.stderr)
            finally:
                runs.unregister(run_file)
    for d in st.pending_results() if st.interrupted else ():  # ended between the Ctrl-C and the simulator's stop
        results.append(d)
        if on_episode and bar is not None:
            on_episode(d, bar)
    paths["run_dir"] = str(st.run_dir)
    paths["interrupted"] = st.interrupted
    paths["error"] = stop_error
    return results, paths


MODELS = Path("models")


def _nao_adapter(choice: str | None, advice: list[str]) -> str:
    """The Nao's input adapter: the one asked for, else models/adapter-best when it exists,
    else the geometric one; says on stderr which, and adds to `advice` what makes a learned one."""
    if choice:
        return choice
    from services.learned import model_exists
    best = MODELS / "adapter-best"
    if model_exists(best):
        print(f"nao: input adapter {best} (learned; `--adapter geometric` for the hand-modelled one)", file=sys.stderr)
        return str(best)
    print(f"nao: input adapter: the hand-modelled geometric one (there is no {best})", file=sys.stderr)
    advice.append(f"a learned input adapter: `robograft calibrate && robograft adapt` writes {best}; "
                  "`robograft adapt --quick` writes a rough one to recordings/quick/models/adapter-best "
                  "(use it with --adapter)")
    return "geometric"


def mappers_chosen_through() -> dict[str, list[str]]:
    """Adapter -> the learned mappers of models/ that validation chose through it (their .json's
    `selected_on.adapter`): a mapper learned through one adapter is matched to that adapter."""
    from services.learned import model_exists
    out: dict[str, list[str]] = {}
    for js in sorted(MODELS.glob("mapper-*.json")):
        try:
            sel = json.loads(js.read_text()).get("selected_on")
        except (OSError, ValueError):
            continue
        if isinstance(sel, dict) and isinstance(sel.get("adapter"), str) and model_exists(js.with_suffix("")):
            out.setdefault(sel["adapter"], []).append(str(js.with_suffix("")))
    return out


def _nao_mapper(choice: str | None, advice: list[str], adapter: str | None = None) -> str:
    """The Nao's action mapper: the one asked for, else models/mapper-best when it exists, else
    the modelled one; says on stderr which, and adds to `advice` the learned mappers that exist
    for `adapter` (or, with none, where the learned ones are and why there is no mapper-best)."""
    if choice:
        return choice
    from services.learned import model_exists
    best = MODELS / "mapper-best"
    if model_exists(best):
        print(f"nao: action mapper {best} (learned; `--mapper modelled` for the hand-written baseline)", file=sys.stderr)
        return str(best)
    print(f"nao: action mapper: the modelled one (forward -> forward, turn -> turn; there is no {best})", file=sys.stderr)
    chosen = mappers_chosen_through()
    if adapter is not None and (mine := chosen.get(str(Path(adapter)))):  # models/x/ and ./models/x alike
        advice.append(f"a learned action mapper was chosen through {adapter}: --mapper {mine[0]}")
        return "modelled"
    why = (f"{best} is written by `robograft migrate` only when a learned mapper carries the controllers through "
           "models/adapter-best at least as well as the modelled mapper on validation")
    try:
        if json.loads(Path("docs/chapter5.json").read_text())["best"]["ships"] is False:
            why += "; in the run of docs/chapter5.md none did"
    except (OSError, ValueError, KeyError, TypeError):
        pass
    pairs = [f"--adapter {a} --mapper {ms[0]}" for a, ms in sorted(chosen.items())]
    advice.append(f"no learned action mapper for this adapter ({why})"
                  + (". Learned mappers ship with the adapters they were chosen through: " + "; ".join(pairs)
                     if pairs else ""))
    return "modelled"


def _nao_parts(adapter: str | None, mapper: str | None, advice: list[str], controller: str | None = None,
               robot: str = "nao") -> tuple[str, str]:
    """The Nao's adapter and mapper: those asked for; with neither asked for, the pair validation
    chose for this controller (models/<robot>/defaults.json), said on the run's first line; else
    one by one as before."""
    from robograft.bodystack import body_defaults
    if adapter is None and mapper is None and (d := body_defaults(robot, controller, MODELS)) is not None:
        print(f"{robot}: running the configuration validation chose for {d['for']} (models/{robot}/defaults.json, "
              f"docs/defaults-{robot}.md): adapter {d['adapter']}, mapper {d['mapper']} "
              "(--adapter / --mapper run another)", file=sys.stderr)
        return d["adapter"], d["mapper"]
    a = _nao_adapter(adapter, advice)
    return a, _nao_mapper(mapper, advice, a)


def print_advice(advice: list[str]) -> None:
    """What would make a Nao run learned where it was not: said after a run that ran, not before one that fails."""
    for a in advice:
        print(f"nao: {a}", file=sys.stderr)


def _no_mapper(cmd: str, robot: str) -> int:
    print(f"robograft {cmd}: --mapper picks the Nao's action mapper; the {robot}'s is its fixed original "
          "conversion and takes none", file=sys.stderr)
    return 2


def _run_body(ref: str):
    """The declared body a stack or robot name runs (stacks/<ref>.yaml's robot, or the body the
    stack is derived from), or None (a stack of no declared body)."""
    from robograft.launcher import StackError, load_stack
    from sim.bodies import BodyError, load_body
    try:
        spec = load_stack(ref)
        return load_body(spec.get("body") or spec.get("robot"))
    except (StackError, BodyError, TypeError):
        return None


def _misfit_flags(spec: RunSpec, body, cmd: str) -> int | None:
    """An exit code (said on stderr) where --adapter or --mapper does not fit `body` (_run_body's); else None."""
    from sim.bodies import SOURCE
    robot_ref, adapter, mapper = spec.stack, spec.adapter, spec.mapper
    if body is None or body.name == SOURCE:
        if adapter:
            print(f"robograft {cmd}: --adapter maps another body's observation into the {SOURCE}'s; "
                  f"{robot_ref!r} takes none", file=sys.stderr)
            return 2
        if mapper:
            return _no_mapper(cmd, Path(robot_ref).stem)
    elif mapper and mapper != "modelled" and not body.head:
        # Loaded now, so that a mapper that cannot drive this body is refused before anything starts.
        from services.action_mapper import make_mapper
        try:
            make_mapper(body, mapper)
        except (ValueError, OSError) as e:
            print(f"robograft {cmd}: --mapper {mapper}: {e}", file=sys.stderr)
            return 2
    return None


def _body_parts(spec: RunSpec, body, advice: list[str]) -> tuple[str | None, str | None]:
    """(adapter, mapper) a run of `robot_ref` uses, from the flags and the body's declaration: none
    on the controllers' own body; on a body with a head (the learned adapters' and mappers' format)
    what was asked, else what validation chose; on another body the asked or the geometric adapter
    and its modelled mapper."""
    from sim.bodies import SOURCE
    adapter, mapper = spec.adapter, spec.mapper
    if body is None or body.name == SOURCE:
        return None, None
    if body.head:
        return _nao_parts(adapter, mapper, advice, spec.controller, body.name)
    if adapter is None and mapper is None:
        from robograft.bodystack import body_defaults
        d = body_defaults(body.name, spec.controller, MODELS)
        if d is not None and d["mapper"] == "modelled":  # a body without a head runs its modelled mapper
            print(f"{body.name}: running the configuration validation chose for {d['for']} "
                  f"(models/{body.name}/defaults.json, docs/defaults-{body.name}.md): adapter {d['adapter']}, "
                  "mapper modelled (--adapter runs another)", file=sys.stderr)
            return d["adapter"], "modelled"
    return adapter or "geometric", mapper or _headless_mapper(body)


def _headless_mapper(body) -> str:
    """A body without a head: the learned mapper `robograft migrate --to BODY` shipped
    (models/<body>/mapper-best, written only when it beat the modelled mapper on validation)
    when there is one, else its modelled mapper; said on stderr."""
    from services.learned import model_exists
    best = MODELS / body.name / "mapper-best"
    if body.cmd_format == "nao" and model_exists(str(best)):
        print(f"{body.name}: action mapper {best} (learned, chosen on validation by `robograft migrate --to "
              f"{body.name}`; `--mapper modelled` for the one derived from its declaration)", file=sys.stderr)
        return str(best)
    return "modelled"


def _pass_parts(spec: RunSpec, body, adapter: str | None, mapper: str | None) -> RunSpec:
    """`spec` with the stack's adapter and action mapper given their models: as extra arguments,
    and the adapter as {adapter} too, which a stack derived from a body takes."""
    if adapter is None:
        return spec
    extra = {"adapter": ["--model", adapter]}
    if mapper != "modelled" or body.head:
        extra["action_mapper"] = ["--model", mapper]
    return spec.but(adapter=adapter, extra_args=extra)


def cmd_up(args) -> int:
    return run_up(RunSpec.from_args(args, args.stack_name))


def run_up(spec: RunSpec) -> int:
    def show(d, bar):
        extra = f" ({d['crash_with']})" if d.get("crash_with") else ""
        bar.write(f"{d['scenario']:<14} #{d['index']}  {d['outcome']}{extra}  {d['time_s']:.1f} s")
    body = _run_body(spec.stack)
    if (rc := _misfit_flags(spec, body, "up")) is not None:
        return rc
    check_run_args(spec)
    advice: list[str] = []
    adapter, mapper = _body_parts(spec, body, advice)
    spec = _pass_parts(spec, body, adapter, mapper)
    if spec.foxglove is not None:  # the recorder serves its standard channels live
        spec = spec.but(extra_args={**spec.extra_args, "recorder": ["--foxglove", str(spec.foxglove)]})
        print(f"Foxglove: open a connection to ws://127.0.0.1:{spec.foxglove}", file=sys.stderr)
    results, paths = run_stack(spec, show)
    if results:
        summary = summarise(results)
        print(format_table(summary, paths["interrupted"] or ""))
        print(disturbance_note(summary))
    for k in ("mcap", "rrd"):
        if paths.get(k):
            print(f"{k}: {paths[k]}")
    print(f"logs: {paths['run_dir']}/logs")
    print(runs.size_note(Path(paths["run_dir"])))
    if paths["error"] is not None:  # the recording stopped short: the run failed, table or not
        raise paths["error"]
    if paths["interrupted"]:
        return INTERRUPTED
    print_advice(advice)
    return 0


_RAY_PIPE = None  # a Ray worker's pipeline for `eval --ray`, built once by _ray_init


def _ray_init(spec: tuple) -> None:
    global _RAY_PIPE
    from robograft.pipeline import Pipeline
    robot, controller, behaviour, adapter, mapper = spec
    _RAY_PIPE = Pipeline(robot, controller, behaviour, adapter=adapter, mapper=mapper)


def _ray_episode(task) -> dict:
    from sim.scenario import parse
    sc, i = task
    return _RAY_PIPE.run(parse({"scenarios": [sc]})[0], i).to_dict()


def cmd_eval(args) -> int:
    spec = RunSpec.from_args(args, args.robot)
    if spec.ray is not None:
        spec = spec.but(in_process=True)  # Ray runs the cores' episodes, not stacks: the bus stays zenoh's
    body = _run_body(spec.stack)
    if (rc := _misfit_flags(spec, body, "eval")) is not None:
        return rc
    check_run_args(spec)
    advice: list[str] = []
    adapter, mapper = _body_parts(spec, body, advice)
    spec = _pass_parts(spec, body, adapter, mapper)
    if spec.in_process:
        from tqdm import tqdm

        from robograft.pipeline import Pipeline
        from sim import scenario
        try:
            pipe = Pipeline(spec.stack, spec.controller, spec.behaviour, adapter=adapter, mapper=mapper or "modelled")
        except OSError as e:  # a model file that is not there: one line naming it, not a traceback
            print(f"robograft: error: {e}", file=sys.stderr)
            return 2
        plan = [(s, i) for s in scenario.load(spec.scenarios) for i in range(spec.episodes)]
        results, interrupted = [], None
        try:
            if spec.ray is not None:  # the same episodes on Ray's workers, each building this pipeline once
                from robograft import pool
                bar = tqdm(total=len(plan), desc="on Ray", unit="ep", file=sys.stderr, leave=False)
                parts = (spec.stack, spec.controller, spec.behaviour, adapter, mapper or "modelled")
                results = pool.current().map(_ray_episode, [(s.to_dict(), i) for s, i in plan], init=_ray_init,
                                             initargs=(parts,), done=lambda i, d: bar.update())
                bar.close()
            else:
                for s, i in tqdm(plan, desc="in-process", unit="ep", file=sys.stderr, leave=False):
                    results.append(pipe.run(s, i).to_dict())
        except KeyboardInterrupt:
            interrupted = f"run interrupted: {len(results)} of {len(plan)} episode(s)"  # the table's title says it
        paths = {}
    else:
        results, paths = run_stack(spec)
        interrupted = paths["interrupted"]
    summary = summarise(results)
    where = ("in-process" + (" on Ray" if spec.ray is not None else "")) if spec.in_process else \
        f"over the bus ({spec.mode})"
    via = f" via adapter {adapter}, mapper {mapper}" if adapter else ""
    print(format_table(summary, f"{spec.stack}{via} / {spec.controller} {spec.behaviour} / {spec.scenarios} / {where}"
                                + (f" / {interrupted}" if interrupted else "")))
    if not spec.in_process and results:
        print(disturbance_note(summary))
    for k in ("mcap", "rrd"):
        if paths.get(k):
            print(f"{k}: {paths[k]}")
    if paths.get("run_dir"):
        print(runs.size_note(Path(paths["run_dir"])))
    if spec.json:
        Path(spec.json).parent.mkdir(parents=True, exist_ok=True)
        Path(spec.json).write_text(json.dumps({"robot": spec.stack, "adapter": adapter, "mapper": mapper,
                                               "controller": spec.controller,
                                               "behaviour": spec.behaviour, "scenarios": spec.scenarios,
                                               "episodes_per_scenario": spec.episodes, "where": where,
                                               "interrupted": interrupted,
                                               "error": str(paths["error"]) if paths.get("error") else None,
                                               "summary": summary, "episodes": results}, indent=1))
        print(f"json: {spec.json}")
    if paths.get("error") is not None:  # the recording stopped short: the run failed, table or not
        raise paths["error"]
    if interrupted:
        return INTERRUPTED
    print_advice(advice)
    return 0


VIA_WIDE_RESULTS = Path("docs/migrations/via-wide/chapter5.json")
"""the migration through adapter-wide with the mapper learned there: what demo part 3 runs and cites"""


def _measured_line(results: Path, nao_row: str, pioneer_row: str) -> str:
    """' <results> measures it: N % of M report episodes, the Pioneer K %.' read from a migrate
    results file; '' when the file or a row is missing (the demo still runs)."""
    try:
        t = json.loads(Path(results).read_text())["table_5_4"]
        nao, pio = t[nao_row], t[pioneer_row]
        return (f" {results.parent}/chapter5.md measures it: {100 * nao['rate']:.1f} % of {nao['episodes']} "
                f"report episodes, the Pioneer {100 * pio['rate']:.1f} %.")
    except (OSError, ValueError, KeyError, TypeError):
        return ""


def _fair_line(results: Path, controller: str, row: str) -> str:
    """' <page> measures it: N % of M report episodes, the Pioneer given its footprint K %.' read
    from a fairscore results file; '' when the file or a row is missing (the demo still runs)."""
    try:
        rows = json.loads(Path(results).read_text())["controllers"][controller]
        me, src = rows[row], rows["source, target's footprint"]
        return (f" {results.with_suffix('.md')} measures it: {100 * me['rate']:.1f} % of {me['episodes']} report "
                f"episodes, the Pioneer given its footprint {100 * src['rate']:.1f} %.")
    except (OSError, ValueError, KeyError, TypeError):
        return ""


def cmd_demo(args) -> int:
    """The main job as it stands: the Pioneer's controllers on the Pioneer, then moved onto
    the Nao through its input adapter."""
    # The Pioneer's original (defined) controller migrates: 9 of 9 approach episodes succeed
    # through models/adapter-best. models/controller-best through it succeeds on 3 of 9 of
    # them (it stops in the band by the adapted size, turned off the notebook, and the judge's
    # virtual Pioneer camera scores it outside); docs/chapter4.md has both on the combined set.
    policy = "defined"
    print("robograft demo, part 1: the Pioneer stack over the bus on the combined scenario set (lockstep,\n"
          "defined approach + avoid controller), recorded to MCAP and Rerun.\n")
    spec = RunSpec(stack="pioneer", scenarios="combined", rerun="save", listen=args.listen, behaviour="combined")
    rc = run_up(spec)
    if rc == INTERRUPTED:
        return rc
    print(f"\nrobograft demo, part 2: the migration of chapter 4 — the Pioneer's controller ({policy}) on the Nao,\n"
          "through the Nao's input adapter (its view turned into what the Pioneer would see), the gaze moving\n"
          "its head, and the modelled action mapper (forward -> forward, turn -> turn), on the approach set.\n")
    spec = RunSpec(stack="nao", scenarios="approach", rerun="save", listen=args.listen, behaviour="approach",
                   controller=policy, mapper="modelled")
    rc = run_up(spec) or rc
    if rc == INTERRUPTED:
        return rc
    from services.learned import model_exists

    def have(*stems):
        return all(model_exists(m) for m in stems)
    learned, wide, reach = Path("models/controller-best-env"), Path("models/adapter-wide"), Path("models/mapper-via-wide")
    if have(learned, wide, reach):
        # What validation chose (docs/migrations.md, last section): the learned controller held
        # in its envelope, the wide learned adapter, and the mapper learned through it by reach
        # matching; the rates are read from that run's results.
        print(f"\nrobograft demo, part 3: the learned migration — the controller learned from demonstration on the\n"
              f"Pioneer, its inputs held where the Pioneer fed it ({learned}, approach + avoid, chapter 3), on the\n"
              f"Nao through the wide learned adapter ({wide}, beyond chapter 4) and the action mapper learned from\n"
              f"both robots' random exploration ({reach}, reach matching, beyond chapter 5); on the combined set\n"
              f"(the ball between the Nao and the notebook).{_measured_line(VIA_WIDE_RESULTS, 'nao_learned_best', 'pioneer_learned')}\n")
        spec = RunSpec(stack="nao", scenarios="combined", rerun="save", listen=args.listen, behaviour="combined",
                       controller=str(learned), adapter=str(wide), mapper=str(reach))
        rc = run_up(spec) or rc
    elif have("models/controller-best"):
        learned = Path("models/controller-best")
        mapper = Path("models/mapper-best")
        has_mapper = have(mapper)
        print(f"\nrobograft demo, part 3: the learned migration — the controller learned from demonstration on the\n"
              f"Pioneer ({learned}, approach + avoid, chapter 3) on the Nao through the learned adapter (chapter 4)\n"
              + (f"and the action mapper learned from both robots' exploration ({mapper}, chapter 5),\n"
                 if has_mapper else "and the modelled action mapper (there is no models/mapper-best),\n")
              + "on the combined set (the ball between the Nao and the notebook). docs/chapter5.md measures it.\n")
        spec = RunSpec(stack="nao", scenarios="combined", rerun="save", listen=args.listen, behaviour="combined",
                       controller=str(learned))
        rc = run_up(spec) or rc
    if rc == INTERRUPTED:
        return rc
    memory, via = Path("models/adapter-memory"), Path("models/mapper-via-memory")
    if have(memory, via):
        print(f"\nrobograft demo, part 4: both sides learned around the Pioneer's own controller — the defined\n"
              f"controller on the Nao through the adapter that learns visibility and memory ({memory}, chapter 4)\n"
              f"and the action mapper learned from both robots' exploration through it ({via}, chapter 5),\n"
              f"on the combined set.{_measured_line(Path('docs/migrations/via-memory/chapter5.json'), 'nao_defined_best', 'pioneer_defined')}\n")
        spec = RunSpec(stack="nao", scenarios="combined", rerun="save", listen=args.listen, behaviour="combined",
                       adapter=str(memory), mapper=str(via))
        rc = run_up(spec) or rc
        if rc == INTERRUPTED:
            return rc
    print("\nrobograft demo, part 5: a third body, declared only by its file (sim/bodies/omni.yaml: a holonomic\n"
          "base with a low wide camera tilted up, no head). Its stack is derived from the file: the defined\n"
          "controller through the geometric adapter and the modelled mapper, both derived from the two bodies'\n"
          "declarations, on the combined set."
          f"{_fair_line(Path('docs/fairscore-omni.json'), 'defined', 'target, modelled parts')}\n")
    spec = RunSpec(stack="omni", scenarios="combined", rerun="save", listen=args.listen, behaviour="combined")
    rc = run_up(spec) or rc
    print("\nopen a timeline with:  .venv/bin/rerun <one of the .rrd files above>")
    return rc


def add_run_args(p, mode_default="lockstep"):
    p.add_argument("--episodes", type=positive_int, default=1, help="seeded episodes per scenario (>= 1)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=mode_default,
                   help="lockstep: deterministic, as fast as the stack goes; realtime: 10 Hz wall clock")
    p.add_argument("--scenarios", default="approach",
                   help="a shipped set (`robograft scenarios` lists them) or a JSON file")
    p.add_argument("--listen", default=None,
                   help=f"endpoint of the embedded router, tcp/HOST:PORT (default {DEFAULT_ENDPOINT}); with --connect, "
                        "where peer sessions listen (e.g. tcp/192.0.2.3:0)")
    p.add_argument("--session", choices=("auto", "client", "peer"), default="auto",
                   help="services' zenoh sessions: through the router (client) or linked directly (peer); auto "
                        "(default): peer for a stack on this host alone, client with --secure, --tls, --access, "
                        "--connect or a --listen beyond loopback")
    p.add_argument("--secure", action="store_true",
                   help="user/password and ACL on the embedded router: only the simulator puts sensors, only the "
                        "action mapper cmd, only the launcher @ctl; observers read with <run>/access/observer.json5 "
                        "(client sessions; needed to --listen beyond loopback)")
    p.add_argument("--insecure", action="store_true",
                   help="listen beyond loopback without access control (a private network you trust)")
    p.add_argument("--behaviour", choices=("approach", "avoid", "combined"), default="combined",
                   help="which of the controller's behaviours run")
    p.add_argument("--run-timeout", type=positive_float, default=None, metavar="S",
                   help="end the run with an error if it has not finished within S wall seconds")


RERUN_HELP = "Rerun sink: off, save to recordings/<run>/<robot>.rrd, or connect to a running viewer"


def build_parser(procedures: bool = True) -> argparse.ArgumentParser:
    """The whole CLI; without `procedures`, the product's own commands only (the procedures'
    modules, experiments/, are then not imported)."""
    p = argparse.ArgumentParser(prog="robograft", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"robograft {catalog.version()}")
    sub = p.add_subparsers(dest="cmd", required=True)
    up = sub.add_parser("up", help="start a stack and run its episodes")
    up.add_argument("stack_name", help="stack name (stacks/<name>.yaml) or file")
    add_run_args(up)
    up.add_argument("--connect", default=None, metavar="EP",
                    help="run against a router elsewhere (`robograft router`) instead of an embedded one")
    up.add_argument("--only", default=None, metavar="SVC,SVC",
                    help="start only these services of the stack (the rest run on other hosts)")
    up.add_argument("--access", default=None, metavar="DIR",
                    help="with --connect: a copy of the access directory of a `robograft router --secure`; the "
                         "part's services and launcher authenticate with their roles' credentials in it")
    up.add_argument("--tls", default=None, metavar="DIR",
                    help="with --connect tls/HOST:PORT: mutual TLS with DIR/ca.pem, cert.pem and key.pem "
                         "(README 'Across hosts' makes them)")
    up.add_argument("--rerun", choices=("off", "save", "connect"), default="save", help=RERUN_HELP)
    up.add_argument("--record", choices=("all", "no-camera", "none"), default="all",
                    help="what the run's .mcap and .rrd keep: all (camera frames as JPEG), all but the camera "
                         "frames, or nothing")
    up.add_argument("--foxglove", type=int, nargs="?", const=8765, default=None, metavar="PORT",
                    help="serve the recording's standard channels live over the Foxglove WebSocket protocol on "
                         "127.0.0.1:PORT (8765 if no PORT is given; default: not served)")
    up.add_argument("--controller", default="defined", help="the Pioneer's controller: 'defined' or models/NAME")
    up.add_argument("--run-dir", default=None, help="where recordings and logs go (default recordings/<run>)")
    up.add_argument("--adapter", default=None,
                    help="a body other than the Pioneer: input adapter, 'geometric' or models/NAME (default: what "
                         "`robograft defaults` chose for the controller, models/<body>/defaults.json; else "
                         "models/adapter-best on the Nao, geometric elsewhere)")
    up.add_argument("--mapper", default=None,
                    help="a body with a head (the Nao): action mapper, 'modelled' or models/NAME (default: what "
                         "`robograft defaults` chose for the controller; else models/mapper-best if it exists)")
    up.set_defaults(fn=cmd_up)
    ev = sub.add_parser("eval", help="seeded episodes -> success rate table")
    ev.add_argument("--robot", default="pioneer", help="the robot's stack (stacks/<robot>.yaml)")
    ev.add_argument("--controller", default="defined", help="'defined' or models/NAME")
    ev.add_argument("--adapter", default=None,
                    help="a body other than the Pioneer: input adapter, 'geometric', 'identity' or models/NAME (default: "
                         "what `robograft defaults` chose for the controller, models/<body>/defaults.json; else "
                         "models/adapter-best on the Nao, geometric elsewhere)")
    ev.add_argument("--mapper", default=None,
                    help="a body with a head (the Nao): action mapper, 'modelled' or models/NAME (default: what "
                         "`robograft defaults` chose for the controller; else models/mapper-best if it exists)")
    add_run_args(ev)
    ev.add_argument("--in-process", action="store_true", help="run the cores without a bus (same trajectories)")
    ev.add_argument("--json", default=None, help="write the numbers to this file (default: none)")
    ev.add_argument("--rerun", choices=("off", "save", "connect"), default="off", help=RERUN_HELP)
    ev.add_argument("--record", choices=("all", "no-camera", "none"), default="all",
                    help="what the run's .mcap and .rrd keep: all (camera frames as JPEG), all but the camera "
                         "frames, or nothing")
    ev.set_defaults(fn=cmd_eval)
    control.add_parsers(sub)
    de = sub.add_parser("demo", help="the main job as it stands")
    de.add_argument("--listen", default=DEFAULT_ENDPOINT, help="endpoint of the embedded router, tcp/HOST:PORT")
    de.set_defaults(fn=cmd_demo)
    catalog.add_parsers(sub)
    runs.add_parser(sub)
    from robograft import chaos, compose, drive, lerobot_io, replay, router
    drive.add_parser(sub)
    # multi-host runs, docker-compose.yml, replays, LeRobot datasets, faults across hosts
    for m in (router, compose, replay, lerobot_io, chaos):
        m.add_parser(sub)
    for ep in procedure_commands() if procedures else ():
        ep.load()(sub)
    from robograft import pool
    for name in RAY_COMMANDS:
        if name in sub.choices:
            pool.add_ray_arg(sub.choices[name])
    show_defaults(p)
    return p


RAY_COMMANDS = ("eval", "lfd", "adapt", "migrate", "reproduce")
"""the commands that run many episodes or trainings, so take `--ray [ADDRESS]` (robograft.pool);
one place adds it, so the procedures' parsers stay as they are"""


def needs_procedures(argv: list[str], product: set[str]) -> bool:
    """Whether parsing `argv` needs the procedures' commands: not for `--version` nor for a
    command of the product's own (`ps` starts without importing experiments/); yes for the
    top-level help and for anything else (an unknown command's error lists every command)."""
    for a in argv:
        if a in ("-h", "--help"):
            return True
        if a == "--version":
            return False
        if not a.startswith("-"):
            return a not in product
    return True


def procedure_commands():
    """The commands of the thesis's procedures (experiments/) and benchmarks (bench/).

    They are declared as `robograft.commands` entry points in pyproject.toml, each an
    `add_parser(subparsers)`: the product finds them without importing upwards."""
    from importlib.metadata import entry_points
    return sorted(entry_points(group="robograft.commands"), key=lambda e: e.name)


# Flags retired so that one concept has one name in every command (tests/test_flags.py walks
# every command's options to hold it): typed anyway, they are refused with the name to use.
RENAMED = {"--policy": ("--controller",), "--models": ("--models-dir",), "--workers": ("--jobs",),
           "--dir": ("--models-dir", "--recordings"), "--work": ("--recordings",), "--docs": ("--out-dir",)}


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """Every command's parser by its name (`up`, `eval`, ..., the procedures')."""
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {o for a in parser._actions for o in a.option_strings}


def unrecognized(extra: list[str], cmd: str, parser: argparse.ArgumentParser) -> str:
    """What `robograft CMD` says of arguments it does not take: each flag with the one it
    means, a close spelling of one of its own, or the commands that do take it."""
    subs = subcommands(parser)
    mine = _options(subs[cmd])
    hints = []
    for tok in extra:
        flag = tok.split("=", 1)[0]
        if not flag.startswith("--"):
            continue
        if flag in RENAMED and (now := [n for n in RENAMED[flag] if n in mine]):
            hints.append(f"{flag} is called {now[0]} (the name every command uses)")
        elif close := difflib.get_close_matches(flag, sorted(mine), n=1, cutoff=0.75):
            hints.append(f"did you mean {close[0]}?")
        elif others := [name for name, p in subs.items() if name != cmd and flag in _options(p)]:
            hints.append(f"{flag} is an option of {', '.join(others)}, not of {cmd} (`robograft {cmd} -h` lists its own)")
    return f"unrecognized arguments: {' '.join(extra)}" + "".join(f"; {h}" for h in hints)


def parse_args(parser: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    """`parser.parse_args`, except that an argument a command does not take is refused by that
    command's own parser (its usage, not the top level's), with a hint."""
    args, extra = parser.parse_known_args(argv)
    if extra:
        subcommands(parser)[args.cmd].error(unrecognized(extra, args.cmd, parser))
    return args


def _interrupt(signum, frame):
    _STOPPED_BY.append(signum)
    raise KeyboardInterrupt


def exit_code(rc: int) -> int:
    """A stop by signal exits 128 + its number, as the shell reports a process it killed:
    143 for SIGTERM, 129 for SIGHUP, 130 for Ctrl-C. The commands say INTERRUPTED for all."""
    if rc == INTERRUPTED and _STOPPED_BY:
        return 128 + _STOPPED_BY[0]
    return rc


def main(argv=None) -> int:
    import signal
    # SIGTERM stops a stack as Ctrl-C does (children stopped, recordings finalised); and a
    # shell's background job has SIGINT ignored, so take it back.
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGHUP, _interrupt)  # a closed terminal: the same clean stop
    signal.signal(signal.SIGINT, signal.default_int_handler)
    _STOPPED_BY.clear()
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(procedures=False)
    if needs_procedures(argv, set(next(a for a in parser._actions if a.dest == "cmd").choices)):
        parser = build_parser()
    args = parse_args(parser, argv)
    from robograft import pool
    pool.apply_ray_arg(args)
    try:
        return exit_code(args.fn(args) or 0)
    except KeyboardInterrupt:
        if runs.CUT_SHORT:
            # A stop given up (Ctrl-C three times): the services end with this process (each
            # has a parent-death signal and watches our pid), and the recorder finishes its
            # file. Leave at once: a stop cut short leaves zenoh's callback threads, which a
            # normal exit would wait for, and the services would wait for this process.
            print("\nleaving now; the services stop with the launcher", file=sys.stderr)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(exit_code(INTERRUPTED))
        print("\ninterrupted", file=sys.stderr)  # outside a run (which stops its stack itself)
        return exit_code(INTERRUPTED)
    except BrokenPipeError:
        # Whoever read our output went away (`robograft ps | head`): not an error of ours.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as e:  # noqa: BLE001 - a user's mistake gets words; a bug keeps its traceback
        said = explain(e)
        if said is None:
            if not isinstance(e, (ValueError, RuntimeError)):
                raise
            said = (str(e), 2)
        print(f"robograft: error: {said[0]}", file=sys.stderr)
        return said[1]


if __name__ == "__main__":
    raise SystemExit(main())
