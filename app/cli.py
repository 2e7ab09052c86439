"""The ``magrehab`` command line: the composition root. Commands stay thin; work lives in the cores.

Every user error (bad file, bad flag) is raised as ``UserInputError`` and printed by ``main`` as one
line on stderr with exit code 2 — never a traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from magrehab.contracts.errors import UserInputError

app = typer.Typer(
    name="magrehab",
    help="Monitoring and safety supervisor for a magnetically coupled upper-limb rehabilitation robot.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
characterize_app = typer.Typer(help="The paper's static and dynamic characterisation trials, in the model.",
                               no_args_is_help=True)
app.add_typer(characterize_app, name="characterize")

PlatformOpt = Annotated[
    Path | None, typer.Option("--platform", help="Platform parameter file (default: the shipped one).")
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")]
CalibrationOpt = Annotated[
    Path | None, typer.Option("--calibration", help="Overrides of platform-file keys (`magrehab calibrate --out`) "
                              "for what magrehab believes; a simulated plant ignores them.")
]


def _emit_json(obj: object) -> None:
    sys.stdout.write(json.dumps(obj, indent=None, allow_nan=False) + "\n")


@characterize_app.command("static")
def characterize_static(platform: PlatformOpt = None, json_out: JsonOpt = False) -> None:
    """Bottom magnet locked, increasing calibration load pulling the top magnet: offset vs load."""
    from magrehab.contracts.config import load_platform
    from magrehab.drivers.sim.characterization import render_static_table, static_trial

    result = static_trial(load_platform(platform))
    if json_out:
        _emit_json(result)
    else:
        render_static_table(result)


@characterize_app.command("dynamic")
def characterize_dynamic(platform: PlatformOpt = None, json_out: JsonOpt = False) -> None:
    """60 cm travel at 10, 20 and 30 RPM with 0–1000 g on the armrest, on the simulated plant."""
    from magrehab.contracts.config import load_platform
    from magrehab.drivers.sim.characterization import dynamic_trial, render_dynamic_table

    result = dynamic_trial(load_platform(platform))
    if json_out:
        _emit_json(result)
    else:
        render_dynamic_table(result)


@app.command("sim")
def sim(
    scenario: Annotated[Path | None, typer.Option("--scenario", help="Scenario TOML (docs/scenarios.md).")] = None,
    rate: Annotated[float | None, typer.Option("--rate", help="SAMPLE rate in Hz (default: the platform's).")] = None,
    platform: PlatformOpt = None,
    truth: Annotated[Path | None, typer.Option(
        "--truth", help="Write the ground truth as JSON lines (simulation only).")] = None,
    command_timeout: Annotated[float | None, typer.Option(
        "--command-timeout", help="Firmware command timeout (s).")] = None,
    duration: Annotated[float | None, typer.Option("--duration", help="Stop after this much device time (s).")] = None,
    session: Annotated[str | None, typer.Option(
        "--session", help="Also join this session's bus as node 'sim' (truth out, fault injections in).")] = None,
    listen: Annotated[list[str] | None, typer.Option("--listen", help="Bus endpoint to listen on (repeatable).")
                      ] = None,
    connect: Annotated[list[str] | None, typer.Option("--connect", help="Bus endpoint to connect to (repeatable).")
                       ] = None,
    link: Annotated[Path | None, typer.Option(
        "--link", help="Keep a symlink to the current pty here (survives unplug_serial).")] = None,
    bus_credentials: Annotated[Path | None, typer.Option(
        "--bus-credentials", help="0600 file with the bus identity (sessions: written by the launcher).")] = None,
) -> None:
    """The simulated platform behind a pseudo-terminal: prints the device path, then speaks the serial protocol."""
    from magrehab.contracts.config import load_platform
    from magrehab.drivers.sim.scenario import Scenario, load_scenario
    from magrehab.drivers.sim.simulated import configure, run_sim

    params = configure(load_platform(platform), rate_hz=rate, command_timeout_s=command_timeout)
    scen = load_scenario(scenario) if scenario is not None else Scenario()
    bus_args = None
    if session is not None:
        from magrehab.contracts.node_args import node_parser, parse_node_args

        argv = ["--session", session, *(f"--listen={e}" for e in listen or ()),
                *(f"--connect={e}" for e in connect or ()),
                *([f"--bus-credentials={bus_credentials}"] if bus_credentials is not None else [])]
        bus_args = parse_node_args(node_parser("magrehab sim", "sim bus flags"), argv)
    elif listen or connect or bus_credentials:
        raise UserInputError("--listen/--connect/--bus-credentials: need --session (the bus is optional for the "
                             "simulator)")
    raise SystemExit(run_sim(params, scen, truth_path=truth, duration_s=duration, bus_args=bus_args,
                             link_path=link))


@app.command("demo")
def demo(
    duration: Annotated[float | None, typer.Option("--duration", help="Stop after this many seconds.")] = None,
    scenario: Annotated[Path | None, typer.Option("--scenario", help="Scenario TOML for the simulator.")] = None,
    platform: PlatformOpt = None,
) -> None:
    """Drive the simulated platform back and forth at 15 RPM over its serial port, with a live status."""
    from magrehab.app.demo import run_demo
    from magrehab.contracts.config import load_platform

    raise SystemExit(run_demo(load_platform(platform), platform_path=platform, scenario_path=scenario,
                              duration_s=duration))


@app.command("evaluate")
def evaluate_cmd(
    scenarios: Annotated[list[Path], typer.Argument(help="Scenario files or directories of them.")],
    protocol: Annotated[Path | None, typer.Option("--protocol", help="Trajectory protocol for every scenario "
                                                  "(default: the scenario's own, else paper-15rpm).")] = None,
    platform: PlatformOpt = None,
    jobs: Annotated[int, typer.Option("--jobs", "-j", min=1, max=64,
                                      help="Scenarios run in parallel (processes); results are identical.")] = 1,
    calibration: CalibrationOpt = None,
    believe_plant: Annotated[bool, typer.Option(
        "--believe-plant", help="magrehab believes each scenario's true plant (the platform file × the "
        "scenario's plant factors), as a perfect `calibrate` would write it: the figures no calibration can "
        "beat.")] = False,
    json_out: JsonOpt = False,
) -> None:
    """Run scenarios in one process (simulated platform + the live cores), deterministic and fast: RMSE."""
    from magrehab.app.evaluation import evaluate
    from magrehab.app.evaluation_report import render_evaluation
    from magrehab.contracts.calibration import load_believed
    from magrehab.contracts.config import load_platform
    from magrehab.contracts.paths import DEFAULT_PROTOCOL

    if calibration and believe_plant:
        raise UserInputError("--calibration and --believe-plant: give one (both say what magrehab believes)")
    params = load_platform(platform)
    believed = load_believed(params, calibration) if calibration else None
    result = evaluate(params, scenarios, protocol, DEFAULT_PROTOCOL, jobs=jobs, believed=believed,
                      believe_plant=believe_plant)
    if json_out:
        _emit_json(result)
    else:
        render_evaluation(result)


@app.command("calibrate")
def calibrate_cmd(
    recordings: Annotated[list[Path], typer.Argument(help="Session recordings (.rrd) made with the laser.")],
    out: Annotated[Path, typer.Option("--out", help="Write the identified values here (platform-file keys).")],
    platform: PlatformOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Fit the model (eqs 1-8) to recorded samples: Kd, travel per revolution, friction (not the masses)."""
    from magrehab.app.calibrate import calibrate, read_calibration_inputs, render_text, write_overrides
    from magrehab.contracts.config import load_platform

    params = load_platform(platform)
    result = calibrate(read_calibration_inputs(recordings), params)
    write_overrides(result, out)
    for line in result.refused:
        print(line, file=sys.stderr)
    if json_out:
        _emit_json(result.as_json())
    else:
        render_text(result)


session_app = typer.Typer(help="Run a session: the control loop (or, --isolate, every component as its own "
                          "process) on the bus, with a live status.",
                          no_args_is_help=True)
app.add_typer(session_app, name="session")


@session_app.command("start")
def session_start(
    sim: Annotated[bool, typer.Option("--sim", help="Run on the simulated platform (launches 'magrehab sim').")
                   ] = False,
    port: Annotated[str | None, typer.Option("--port", help="Serial port of the real platform, e.g. /dev/ttyACM0.")
                    ] = None,
    scenario: Annotated[Path | None, typer.Option("--scenario", help="Scenario TOML for the simulator.")] = None,
    protocol: Annotated[Path | None, typer.Option(
        "--protocol", help="Trajectory protocol TOML (default: protocols/paper-15rpm.toml).")] = None,
    duration: Annotated[float | None, typer.Option(
        "--duration", help="End after this many seconds of protocol (default: at the protocol's end).")] = None,
    rate: Annotated[float | None, typer.Option("--rate", help="Simulator SAMPLE rate in Hz (--sim only).")] = None,
    session: Annotated[str | None, typer.Option(
        "--session", help="Session name (default: s-<UTC timestamp>).")] = None,
    connect: Annotated[list[str] | None, typer.Option(
        "--connect", help="Endpoint of a node on another host (e.g. the driver); repeatable.")] = None,
    no_status: Annotated[bool, typer.Option(
        "--no-status", help="One status line per second instead of the live panel (auto when not a TTY).")] = False,
    run_dir: Annotated[Path | None, typer.Option(
        "--run-dir", help="Where endpoints.json and the node logs go (default: recordings/<session>/).")] = None,
    viewer: Annotated[str, typer.Option(
        "--viewer", help="Live Rerun viewer: auto (spawn with a display, else web) | spawn | web | none | "
        "connect=rerun+http://HOST:PORT/proxy.")] = "auto",
    bind: Annotated[str, typer.Option(
        "--bind", help="Address the viewer's servers listen on (default loopback only).")] = "127.0.0.1",
    record: Annotated[Path | None, typer.Option(
        "--record", help="Recording file (default: recordings/<participant>-<UTC timestamp>.rrd).")] = None,
    participant: Annotated[str, typer.Option(
        "--participant", help="Participant code (goes into the recording's name and metadata).")] = "anonymous",
    recover: Annotated[bool, typer.Option(
        "--recover", help="Repair unfinished (footer-less) recordings found at start instead of only naming them.")
                       ] = False,
    platform: PlatformOpt = None,
    calibration: CalibrationOpt = None,
    allow_fault_injection: Annotated[bool, typer.Option(
        "--allow-fault-injection", help="Real hardware: accept software-side fault injection (laser mask in the "
        "driver, kill NODE). Always allowed with --sim.")] = False,
    isolate: Annotated[bool, typer.Option(
        "--isolate", help="One process per component (driver, estimator, scheduler, supervisor) instead of the one "
        "control loop (docs/control-loop.md).")] = False,
    loop_fifo: Annotated[int | None, typer.Option(
        "--loop-fifo", metavar="PRIO", help="Run the control loop's threads under SCHED_FIFO at this priority "
        "(1-99; needs root, CAP_SYS_NICE or rtprio in limits.conf: else one note in its log).")] = None,
    loop_nice: Annotated[int | None, typer.Option(
        "--loop-nice", metavar="N", help="Nice of the control process, and of the session's autogroup when the "
        "kernel's autogroup is on (-20..19; below 0 needs root or CAP_SYS_NICE: else one note in its log).")] = None,
) -> None:
    """Start a session: launch the nodes, show their status, stop the motor and the nodes at the end."""
    from magrehab.app.session import SessionOptions, default_session_name, run_session
    from magrehab.contracts.paths import DEFAULT_PROTOCOL

    opts = SessionOptions(
        session=session or default_session_name(), protocol=protocol or DEFAULT_PROTOCOL, sim=sim, port=port,
        scenario=scenario, rate_hz=rate, duration_s=duration, platform=platform, calibration=calibration,
        connect=tuple(connect or ()),
        status_panel=not no_status and sys.stdout.isatty(), run_dir=run_dir, viewer=viewer, bind=bind,
        record=record, participant=participant, recover=recover,
        allow_fault_injection=allow_fault_injection, isolate=isolate, loop_fifo=loop_fifo,
        loop_nice=loop_nice)
    raise SystemExit(run_session(opts))


SessionNameOpt = Annotated[str | None, typer.Option(
    "--session", help="The running session to address (default: the only one running).")]
EndpointsOpt = Annotated[Path | None, typer.Option(
    "--endpoints", help="The session's endpoints.json (sessions run with --run-dir elsewhere).")]


def _running(session: str | None, endpoints: Path | None):  # -> magrehab.app.run_dir.RunningSession
    from magrehab.app.run_dir import find_session
    from magrehab.contracts.paths import RECORDINGS_DIR

    return find_session(RECORDINGS_DIR, session, endpoints)


def _operator(action: str, session: str | None, endpoints: Path | None) -> None:
    from magrehab.app.operator_cli import operator_action

    raise SystemExit(operator_action(_running(session, endpoints), action))


@session_app.command("pause")
def session_pause(session: SessionNameOpt = None, endpoints: EndpointsOpt = None) -> None:
    """Pause the running session: the motor ramps to rest, the protocol holds its place."""
    _operator("pause", session, endpoints)


@session_app.command("resume")
def session_resume(session: SessionNameOpt = None, endpoints: EndpointsOpt = None) -> None:
    """Resume a paused session."""
    _operator("resume", session, endpoints)


@session_app.command("stop")
def session_stop(session: SessionNameOpt = None, endpoints: EndpointsOpt = None) -> None:
    """Emergency stop: motor disabled at once, latched until 'session reset' (which leads to paused)."""
    _operator("stop", session, endpoints)


@session_app.command("reset")
def session_reset(session: SessionNameOpt = None, endpoints: EndpointsOpt = None) -> None:
    """Clear a latched fault or emergency stop (refused while a fault's cause is still active)."""
    _operator("reset", session, endpoints)


@session_app.command("status")
def session_status_cmd(session: SessionNameOpt = None, endpoints: EndpointsOpt = None,
                       watch: Annotated[bool, typer.Option("--watch", help="Print again every second.")] = False,
                       ) -> None:
    """State and reason, active faults, node liveliness, rates, link; exit 1 if the session is not running."""
    _status(session, endpoints, watch)


def _status(session: str | None, endpoints: Path | None, watch: bool) -> None:
    from magrehab.app.run_dir import is_running

    info = _running(session, endpoints)
    if not is_running(info.run_dir):  # before joining (and importing) the bus: a stale run dir answers at once
        sys.stderr.write(f"magrehab: session {info.session} is not running (its launcher has exited; run dir "
                         f"{info.run_dir})\n")
        raise SystemExit(1)
    from magrehab.app.operator_cli import status

    raise SystemExit(status(info, watch=watch))


inject_app = typer.Typer(help="Fault injection into a running session (refused on real hardware unless the "
                         "session was started with --allow-fault-injection).", no_args_is_help=True)
app.add_typer(inject_app, name="inject")
ForOpt = Annotated[float | None, typer.Option("--for", min=0.001, max=600.0, help="Duration (s).")]


def _inject(kind: str, session: str | None, endpoints: Path | None, duration_s: float | None = None,
            force_n: float | None = None) -> None:
    from magrehab.app.operator_cli import inject

    raise SystemExit(inject(_running(session, endpoints), kind, duration_s, force_n))


@inject_app.command("block-laser")
def inject_block_laser(for_s: ForOpt = None, session: SessionNameOpt = None, endpoints: EndpointsOpt = None) -> None:
    """Block the laser (until unblock-laser, or for --for S)."""
    _inject("block_laser", session, endpoints, for_s)


@inject_app.command("unblock-laser")
def inject_unblock_laser(session: SessionNameOpt = None, endpoints: EndpointsOpt = None) -> None:
    """Unblock the laser."""
    _inject("unblock_laser", session, endpoints)


@inject_app.command("spasm")
def inject_spasm(force: Annotated[float, typer.Option("--force", min=-200.0, max=200.0,
                                                      help="Hand force on the armrest (N, signed).")],
                 for_s: Annotated[float, typer.Option("--for", min=0.001, max=10.0, help="Duration (s).")] = 0.2,
                 session: SessionNameOpt = None, endpoints: EndpointsOpt = None) -> None:
    """A spasm: a force pulse on the armrest (simulated platform only)."""
    _inject("spasm", session, endpoints, for_s, force)


@inject_app.command("unplug-serial")
def inject_unplug_serial(for_s: ForOpt = None, session: SessionNameOpt = None,
                         endpoints: EndpointsOpt = None) -> None:
    """Unplug the serial link for --for S (simulated platform only; default 1 s)."""
    _inject("unplug_serial", session, endpoints, 1.0 if for_s is None else for_s)


@inject_app.command("kill")
def inject_kill(name: Annotated[str, typer.Argument(help="driver, estimator, scheduler, supervisor or sim.")],
                session: SessionNameOpt = None, endpoints: EndpointsOpt = None) -> None:
    """SIGKILL one node of the session (its pid from the run dir's pids.json)."""
    from magrehab.app.operator_cli import kill_node

    raise SystemExit(kill_node(_running(session, endpoints), name))


@app.command("recover")
def recover_cmd(
    file: Annotated[Path, typer.Argument(help="A recording without footer (its writer was killed).")],
    out: Annotated[Path | None, typer.Option("-o", "--out", help="Repaired file (default: <name>.recovered.rrd).")
                   ] = None,
) -> None:
    """Repair a recording whose writer was killed (rerun rrd merge), verify the result, print its path."""
    from magrehab.viz.recordings import recover

    typer.echo(str(recover(file, out)))


@app.command("replay")
def replay_cmd(
    file: Annotated[Path, typer.Argument(help="The recording (.rrd) to replay.")],
    speed: Annotated[str, typer.Option("--speed", help="Multiple of real time (device time), or 'max'.")] = "1",
    loop: Annotated[bool, typer.Option("--loop", help="Start over at the end (needs a finite --speed).")] = False,
    from_s: Annotated[float, typer.Option("--from", help="Start S seconds of device time after the first sample.")
                      ] = 0.0,
    to_s: Annotated[float | None, typer.Option("--to", help="End S seconds of device time after the first sample.")
                    ] = None,
    record: Annotated[Path | None, typer.Option(
        "--record", help="The new recording (default: recordings/<name>-replay-<UTC timestamp>.rrd).")] = None,
    viewer: Annotated[str, typer.Option(
        "--viewer", help="Live Rerun viewer: auto | spawn | web | none | connect=URL.")] = "none",
    bind: Annotated[str, typer.Option("--bind", help="Address the viewer's servers listen on.")] = "127.0.0.1",
    session: Annotated[str | None, typer.Option("--session", help="Session name (default: r-<UTC timestamp>).")
                       ] = None,
    run_dir: Annotated[Path | None, typer.Option(
        "--run-dir", help="Where endpoints.json and the node logs go (default: recordings/<session>/).")] = None,
    no_progress: Annotated[bool, typer.Option("--no-progress", help="No progress bar (auto when not a TTY).")
                           ] = False,
    calibration: CalibrationOpt = None,
    isolate: Annotated[bool, typer.Option(
        "--isolate", help="Over the bus: a replay node, the estimator and supervisor nodes, the viz node (default: "
                          "all in this process).")] = False,
) -> None:
    """Replay a recording through the current estimator and supervisor (open loop), recording the result."""
    from magrehab.app.replay_cli import replay

    raise SystemExit(replay(file, speed=speed, loop=loop, from_s=from_s, to_s=to_s, record=record, viewer=viewer,
                            bind=bind, session=session, run_dir=run_dir, no_progress=no_progress,
                            calibration=calibration, isolate=isolate))


@app.command("report")
def report_cmd(
    file: Annotated[Path, typer.Argument(help="A session recording (.rrd).")],
    json_out: JsonOpt = False,
    plots: Annotated[Path | None, typer.Option("--plots", help="Write the paper-style figures (PNG) here.")] = None,
) -> None:
    """A recorded session's figures: duration, distance, repetitions, RMSE (with truth), detachments, faults."""
    from magrehab.app.report import report
    from magrehab.app.report_text import render_report
    from magrehab.viz.recordings import read_recording

    rec = read_recording(file)
    try:
        result = report(rec)
    except ValueError as e:
        raise UserInputError(f"{file}: {e}") from None
    if not rec.finished:  # a killed writer, or bytes missing at the end: say so, and how to repair it
        typer.echo(f"warning: {file} is unfinished or truncated (no footer, no clean-close marker): its end may be "
                   f"missing; repair a copy with `magrehab recover {file}`", err=True)
    if plots is not None:
        from magrehab.app.report_plots import write_plots

        result["plots"] = [str(p) for p in write_plots(rec, result, plots)]
    if json_out:
        _emit_json(result)
    else:
        render_report(result)


@app.command("node", context_settings={"allow_extra_args": True, "ignore_unknown_options": True,
                                       "help_option_names": []})
def node_cmd(
    ctx: typer.Context,
    name: Annotated[str, typer.Argument(help="control, driver, estimator, scheduler, supervisor or sim.")],
) -> None:
    """Run one node in the foreground (multi-host sessions): NAME, then that node's flags (--session ...)."""
    import os

    from magrehab.contracts.node_names import NODE_MODULES

    if name not in NODE_MODULES:
        raise UserInputError(f"node {name!r}: expected one of {', '.join(NODE_MODULES)}")
    module, lead = NODE_MODULES[name]
    extra = list(ctx.args)
    if name in ("supervisor", "control"):
        extra = _supervisor_limit_args(extra) + extra
    argv = [sys.executable, "-m", module, *lead, *extra]
    sys.stdout.flush()
    os.execv(sys.executable, argv)


docs_app = typer.Typer(help="Documents generated from the code.", no_args_is_help=True)
app.add_typer(docs_app, name="docs")


@docs_app.command("safety")
def docs_safety() -> None:
    """Print docs/safety.md: the state machine, watchdog, recovery and arbitration, from the code."""
    from magrehab.supervisor.safety_doc import render

    sys.stdout.write(render())


def _supervisor_limit_args(args: list[str]) -> list[str]:
    """Default ``--peak-force-n`` / ``--critical-offset-m`` from the model of ``--platform`` (as the launcher does)."""
    from magrehab.contracts.config import load_platform
    from magrehab.estimation.model import PlatformModel

    platform: Path | None = None
    for i, a in enumerate(args):
        if a.startswith("--platform="):
            platform = Path(a.split("=", 1)[1])
        elif a == "--platform" and i + 1 < len(args):
            platform = Path(args[i + 1])
    model = PlatformModel.from_params(load_platform(platform))
    out = []
    if not any(a == "--peak-force-n" or a.startswith("--peak-force-n=") for a in args):
        out.append(f"--peak-force-n={model.peak_force_n!r}")
    if not any(a == "--critical-offset-m" or a.startswith("--critical-offset-m=") for a in args):
        out.append(f"--critical-offset-m={model.critical_offset_m!r}")
    return out


OPERATOR_COMMANDS = ("status", "pause", "resume", "stop", "reset")


def _operator_fast_path(argv: list[str]) -> None:
    """``session status|pause|resume|stop|reset [--session S] [--endpoints F]`` parsed with argparse: typer builds
    a pydantic adapter per parameter value (~0.3 s of imports), too slow for an operator's status or emergency
    stop. Returns (typer parses) for anything else, ``--help`` and any argument this parser does not take."""
    import argparse

    if len(argv) < 2 or argv[0] != "session" or argv[1] not in OPERATOR_COMMANDS:
        return
    parser = argparse.ArgumentParser(add_help=False, exit_on_error=False, allow_abbrev=False)
    parser.add_argument("--session")
    parser.add_argument("--endpoints", type=Path)
    if argv[1] == "status":
        parser.add_argument("--watch", action="store_true")
    try:
        ns, rest = parser.parse_known_args(argv[2:])
    except (argparse.ArgumentError, SystemExit):
        return
    if rest:
        return
    if argv[1] == "status":
        _status(ns.session, ns.endpoints, ns.watch)
    _operator(argv[1], ns.session, ns.endpoints)


def main() -> None:
    """Console entry point: run the app, turning UserInputError into one line and exit code 2."""
    from typer import Abort
    from typer._click.exceptions import NoArgsIsHelpError, UsageError

    try:
        _operator_fast_path(sys.argv[1:])
        if sys.argv[1:2] == ["replay"]:  # argparse: typer's pydantic costs a composed replay's start-up
            from magrehab.app.replay_cli import replay_fast_path

            replay_fast_path(sys.argv[2:])
        code = app(standalone_mode=False)
    except NoArgsIsHelpError as e:
        typer.echo(e.ctx.get_help() if e.ctx else "")
        raise SystemExit(2) from None
    except UsageError as e:
        where = e.ctx.command_path if e.ctx else "magrehab"
        sys.stderr.write(f"magrehab: error: {e.format_message()} (see '{where} --help')\n")
        raise SystemExit(2) from None
    except Abort:
        sys.stderr.write("magrehab: interrupted\n")
        raise SystemExit(130) from None
    except UserInputError as e:
        sys.stderr.write(f"magrehab: error: {e}\n")
        raise SystemExit(e.exit_code) from None
    except KeyboardInterrupt:
        sys.stderr.write("magrehab: interrupted\n")
        raise SystemExit(130) from None
    raise SystemExit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
