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
import json
import os
import sys
from pathlib import Path

from tqdm import tqdm

from bus_schema import DEFAULT_ENDPOINT
from robograft import catalog, control, runs
from robograft.errors import check_run_args, explain
from robograft.evaluation import disturbance_note, format_table, summarise
from robograft.options import positive_float, positive_int, show_defaults

INTERRUPTED = 130  # the shell's code for a command stopped by Ctrl-C (128 + SIGINT)


def _progress(total: int, desc: str):
    return tqdm(total=total, desc=desc, unit="ep", file=sys.stderr, leave=False, dynamic_ncols=True)


def _scenario_count(name: str) -> int:
    from sim import scenario
    return len(scenario.load(name))


def run_stack(args, on_episode=None) -> tuple[list[dict], dict]:
    from robograft.launcher import RecordingIncomplete, Stack
    params = {"episodes": args.episodes, "scenarios": args.scenarios, "mode": args.mode,
              "behaviour": getattr(args, "behaviour", "combined"), "policy": getattr(args, "policy", "defined")}
    if getattr(args, "adapter", None):  # a stack derived from a body takes its adapter as {adapter}
        params["adapter"] = args.adapter
    connect = getattr(args, "connect", None)
    # With --connect there is no embedded router: --listen is where the part's peers listen.
    st = Stack(args.stack, endpoint=(None if connect else args.listen) or DEFAULT_ENDPOINT, params=params,
               rerun=args.rerun, record=getattr(args, "record", "all"), run_dir=getattr(args, "run_dir", None),
               extra_args=getattr(args, "extra_args", None) or {}, session_mode=getattr(args, "session", "auto"),
               connect=connect, only=getattr(args, "only", None), peer_listen=args.listen if connect else None,
               secure=getattr(args, "secure", False), insecure=getattr(args, "insecure", False),
               router_access=getattr(args, "access", None), tls=getattr(args, "tls", None))
    total = _scenario_count(args.scenarios) * args.episodes
    paths = {}
    results = []
    run_file = bar = stop_error = None
    ran = False
    try:
        run_file = runs.register_or_warn(st, command=getattr(args, "cmd", None) or "up")
        st.start()
        if "simulator" in st.only:
            bar = _progress(total, f"{st.robot} {args.mode}")

            def each(d):
                results.append(d)
                bar.update(1)
                if on_episode:
                    on_episode(d, bar)
            st.run_episodes(each, timeout=getattr(args, "run_timeout", None))
            bar.close()
        else:  # the part of the stack on another host runs the episodes
            from robograft import hosts
            print(hosts.describe_end(st, hosts.serve_until_run_end(st, timeout=getattr(args, "run_timeout", None))),
                  file=sys.stderr)
        ran = True
    except KeyboardInterrupt:
        # The run's last event (and so its recording) says it was cut short.
        st.interrupted = f"run interrupted: {{episodes}} of {total} episode(s)"
        if bar is not None:
            bar.close()
        print(f"\nrun interrupted after {len(results)} of {total} episode(s); stopping the stack", file=sys.stderr)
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


def _nao_part(choice: str | None, what: str, flag: str, fallback: str, fallback_is: str, make: str) -> str:
    """A learned part of the Nao's stack: the one asked for, else models/<what>-best when it
    exists, else the hand-written `fallback`; says on stderr which it uses and how to make one."""
    if choice:
        return choice
    from services.learned import model_exists
    best = Path(f"models/{what}-best")
    label = {"adapter": "input adapter", "mapper": "action mapper"}[what]
    if model_exists(best):
        print(f"nao: {label} {best} (learned; `{flag} {fallback}` for {fallback_is})", file=sys.stderr)
        return str(best)
    print(f"nao: no learned {label} ({best}): using the {fallback} one. Make a learned one with\n     {make}",
          file=sys.stderr)
    return fallback


def _nao_adapter(choice: str | None) -> str:
    return _nao_part(choice, "adapter", "--adapter", "geometric", "the hand-modelled one",
                     "robograft calibrate && robograft adapt     (or `robograft adapt --quick` for a rough one)")


def _nao_mapper(choice: str | None) -> str:
    return _nao_part(choice, "mapper", "--mapper", "modelled", "the hand-written baseline (forward -> forward, turn -> turn)",
                     "robograft migrate     (thesis chapter 5: exploration of both robots, then the mappers)")


def _no_mapper(cmd: str, robot: str) -> int:
    print(f"robograft {cmd}: --mapper picks the Nao's action mapper; the {robot}'s is its fixed original "
          "conversion and takes none", file=sys.stderr)
    return 2


def cmd_up(args) -> int:
    def show(d, bar):
        extra = f" ({d['crash_with']})" if d.get("crash_with") else ""
        bar.write(f"{d['scenario']:<14} #{d['index']}  {d['outcome']}{extra}  {d['time_s']:.1f} s")
    args.stack = args.stack_name
    if Path(args.stack).stem != "nao" and getattr(args, "mapper", None):
        return _no_mapper("up", Path(args.stack).stem)
    check_run_args(args, args.stack, args.policy)
    if Path(args.stack).stem == "nao":
        args.extra_args = {"adapter": ["--model", _nao_adapter(getattr(args, "adapter", None))],
                           "action_mapper": ["--model", _nao_mapper(getattr(args, "mapper", None))]}
    if getattr(args, "foxglove", None) is not None:  # the recorder serves its standard channels live
        args.extra_args = {**(getattr(args, "extra_args", None) or {}), "recorder": ["--foxglove", str(args.foxglove)]}
        print(f"Foxglove: open a connection to ws://127.0.0.1:{args.foxglove}", file=sys.stderr)
    results, paths = run_stack(args, show)
    if results:
        summary = summarise(results)
        print(format_table(summary, paths["interrupted"] or ""))
        print(disturbance_note(summary))
    for k in ("mcap", "rrd"):
        if paths.get(k):
            print(f"{k}: {paths[k]}")
    print(f"logs: {paths['run_dir']}/logs")
    if paths["error"] is not None:  # the recording stopped short: the run failed, table or not
        raise paths["error"]
    return INTERRUPTED if paths["interrupted"] else 0


def cmd_eval(args) -> int:
    adapter = mapper = None
    if Path(args.robot).stem != "nao" and args.adapter:
        print(f"robograft eval: --adapter maps a Nao's observation; robot {args.robot!r} takes none", file=sys.stderr)
        return 2
    if Path(args.robot).stem != "nao" and args.mapper:
        return _no_mapper("eval", args.robot)
    check_run_args(args, args.robot, args.controller)
    if Path(args.robot).stem == "nao":
        adapter, mapper = _nao_adapter(args.adapter), _nao_mapper(args.mapper)
        args.extra_args = {"adapter": ["--model", adapter], "action_mapper": ["--model", mapper]}
    if args.in_process:
        from robograft.pipeline import Pipeline
        from sim import scenario
        try:
            pipe = Pipeline(args.robot, args.controller, args.behaviour, adapter=adapter, mapper=mapper or "modelled")
        except OSError as e:  # a model file that is not there: one line naming it, not a traceback
            print(f"robograft: error: {e}", file=sys.stderr)
            return 2
        plan = [(s, i) for s in scenario.load(args.scenarios) for i in range(args.episodes)]
        results, interrupted = [], None
        try:
            for s, i in tqdm(plan, desc="in-process", unit="ep", file=sys.stderr, leave=False):
                results.append(pipe.run(s, i).to_dict())
        except KeyboardInterrupt:
            interrupted = f"run interrupted: {len(results)} of {len(plan)} episode(s)"
            print(f"\n{interrupted}", file=sys.stderr)
        paths = {}
    else:
        args.stack, args.policy = args.robot, args.controller
        results, paths = run_stack(args)
        interrupted = paths["interrupted"]
    summary = summarise(results)
    where = "in-process" if args.in_process else f"over the bus ({args.mode})"
    via = f" via adapter {adapter}, mapper {mapper}" if adapter else ""
    print(format_table(summary, f"{args.robot}{via} / {args.controller} {args.behaviour} / {args.scenarios} / {where}"
                                + (f" / {interrupted}" if interrupted else "")))
    if not args.in_process and results:
        print(disturbance_note(summary))
    for k in ("mcap", "rrd"):
        if paths.get(k):
            print(f"{k}: {paths[k]}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"robot": args.robot, "adapter": adapter, "mapper": mapper,
                                               "controller": args.controller,
                                               "behaviour": args.behaviour, "scenarios": args.scenarios,
                                               "episodes_per_scenario": args.episodes, "where": where,
                                               "interrupted": interrupted,
                                               "error": str(paths["error"]) if paths.get("error") else None,
                                               "summary": summary, "episodes": results}, indent=1))
        print(f"json: {args.json}")
    if paths.get("error") is not None:  # the recording stopped short: the run failed, table or not
        raise paths["error"]
    return INTERRUPTED if interrupted else 0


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
    ns = argparse.Namespace(stack_name="pioneer", episodes=1, scenarios="combined", mode="lockstep",
                            rerun="save", listen=args.listen, behaviour="combined", policy="defined", run_dir=None)
    rc = cmd_up(ns)
    if rc == INTERRUPTED:
        return rc
    print(f"\nrobograft demo, part 2: the migration of chapter 4 — the Pioneer's controller ({policy}) on the Nao,\n"
          "through the Nao's input adapter (its view turned into what the Pioneer would see), the gaze moving\n"
          "its head, and the modelled action mapper (forward -> forward, turn -> turn), on the approach set.\n")
    ns = argparse.Namespace(stack_name="nao", episodes=1, scenarios="approach", mode="lockstep", rerun="save",
                            listen=args.listen, behaviour="approach", policy=policy, run_dir=None, adapter=None,
                            mapper="modelled")
    rc = cmd_up(ns) or rc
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
        ns = argparse.Namespace(stack_name="nao", episodes=1, scenarios="combined", mode="lockstep", rerun="save",
                                listen=args.listen, behaviour="combined", policy=str(learned), run_dir=None,
                                adapter=str(wide), mapper=str(reach))
        rc = cmd_up(ns) or rc
    elif have("models/controller-best"):
        learned = Path("models/controller-best")
        mapper = Path("models/mapper-best")
        has_mapper = have(mapper)
        print(f"\nrobograft demo, part 3: the learned migration — the controller learned from demonstration on the\n"
              f"Pioneer ({learned}, approach + avoid, chapter 3) on the Nao through the learned adapter (chapter 4)\n"
              + (f"and the action mapper learned from both robots' exploration ({mapper}, chapter 5),\n"
                 if has_mapper else "and the modelled action mapper (no models/mapper-best: `robograft migrate` makes one),\n")
              + "on the combined set (the ball between the Nao and the notebook). docs/chapter5.md measures it.\n")
        ns = argparse.Namespace(stack_name="nao", episodes=1, scenarios="combined", mode="lockstep", rerun="save",
                                listen=args.listen, behaviour="combined", policy=str(learned), run_dir=None,
                                adapter=None, mapper=None)
        rc = cmd_up(ns) or rc
    if rc == INTERRUPTED:
        return rc
    memory, via = Path("models/adapter-memory"), Path("models/mapper-via-memory")
    if have(memory, via):
        print(f"\nrobograft demo, part 4: both sides learned around the Pioneer's own controller — the defined\n"
              f"controller on the Nao through the adapter that learns visibility and memory ({memory}, chapter 4)\n"
              f"and the action mapper learned from both robots' exploration through it ({via}, chapter 5),\n"
              f"on the combined set.{_measured_line(Path('docs/migrations/via-memory/chapter5.json'), 'nao_defined_best', 'pioneer_defined')}\n")
        ns = argparse.Namespace(stack_name="nao", episodes=1, scenarios="combined", mode="lockstep", rerun="save",
                                listen=args.listen, behaviour="combined", policy="defined", run_dir=None,
                                adapter=str(memory), mapper=str(via))
        rc = cmd_up(ns) or rc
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


def build_parser() -> argparse.ArgumentParser:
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
    up.add_argument("--policy", default="defined", help="controller: 'defined' or models/NAME")
    up.add_argument("--run-dir", default=None, help="where recordings and logs go (default recordings/<run>)")
    up.add_argument("--adapter", default=None,
                    help="nao: input adapter, 'geometric' or models/NAME (default models/adapter-best if it exists)")
    up.add_argument("--mapper", default=None,
                    help="nao: action mapper, 'modelled' or models/NAME (default models/mapper-best if it exists)")
    up.set_defaults(fn=cmd_up)
    ev = sub.add_parser("eval", help="seeded episodes -> success rate table")
    ev.add_argument("--robot", default="pioneer", help="the robot's stack (stacks/<robot>.yaml)")
    ev.add_argument("--controller", default="defined", help="'defined' or models/NAME")
    ev.add_argument("--adapter", default=None,
                    help="nao: input adapter, 'geometric', 'identity' or models/NAME (default models/adapter-best if it exists)")
    ev.add_argument("--mapper", default=None,
                    help="nao: action mapper, 'modelled' or models/NAME (default models/mapper-best if it exists)")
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
    from robograft import compose, drive, lerobot_io, replay, router
    drive.add_parser(sub)
    for m in (router, compose, replay, lerobot_io):  # multi-host runs, docker-compose.yml, replays, LeRobot datasets
        m.add_parser(sub)
    for ep in procedure_commands():
        ep.load()(sub)
    show_defaults(p)
    return p


def procedure_commands():
    """The commands of the thesis's procedures (experiments/) and benchmarks (bench/).

    They are declared as `robograft.commands` entry points in pyproject.toml, each an
    `add_parser(subparsers)`: the product finds them without importing upwards."""
    from importlib.metadata import entry_points
    return sorted(entry_points(group="robograft.commands"), key=lambda e: e.name)


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    import signal
    # SIGTERM stops a stack as Ctrl-C does (children stopped, recordings finalised); and a
    # shell's background job has SIGINT ignored, so take it back.
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGHUP, _interrupt)  # a closed terminal: the same clean stop
    signal.signal(signal.SIGINT, signal.default_int_handler)
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args) or 0
    except KeyboardInterrupt:
        if runs.CUT_SHORT:
            # A stop given up (Ctrl-C three times): the services end with this process (each
            # has a parent-death signal and watches our pid), and the recorder finishes its
            # file. Leave at once: a stop cut short leaves zenoh's callback threads, which a
            # normal exit would wait for, and the services would wait for this process.
            print("\nleaving now; the services stop with the launcher", file=sys.stderr)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(INTERRUPTED)
        print("\ninterrupted", file=sys.stderr)  # outside a run (which stops its stack itself)
        return INTERRUPTED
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
