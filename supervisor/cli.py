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

from supervisor.errors import UserInputError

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


def _emit_json(obj: object) -> None:
    sys.stdout.write(json.dumps(obj, indent=None, allow_nan=False) + "\n")


@characterize_app.command("static")
def characterize_static(platform: PlatformOpt = None, json_out: JsonOpt = False) -> None:
    """Bottom magnet locked, increasing calibration load pulling the top magnet: offset vs load."""
    from drivers.characterization import render_static_table, static_trial
    from supervisor.config import load_platform

    result = static_trial(load_platform(platform))
    if json_out:
        _emit_json(result)
    else:
        render_static_table(result)


@characterize_app.command("dynamic")
def characterize_dynamic(platform: PlatformOpt = None, json_out: JsonOpt = False) -> None:
    """60 cm travel at 10, 20 and 30 RPM with 0–1000 g on the armrest, on the simulated plant."""
    from drivers.characterization import dynamic_trial, render_dynamic_table
    from supervisor.config import load_platform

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
) -> None:
    """The simulated platform behind a pseudo-terminal: prints the device path, then speaks the serial protocol."""
    from drivers.scenario import Scenario, load_scenario
    from drivers.simulated import configure, run_sim
    from supervisor.config import load_platform

    params = configure(load_platform(platform), rate_hz=rate, command_timeout_s=command_timeout)
    scen = load_scenario(scenario) if scenario is not None else Scenario()
    raise SystemExit(run_sim(params, scen, truth_path=truth, duration_s=duration))


@app.command("demo")
def demo(
    duration: Annotated[float | None, typer.Option("--duration", help="Stop after this many seconds.")] = None,
    scenario: Annotated[Path | None, typer.Option("--scenario", help="Scenario TOML for the simulator.")] = None,
    platform: PlatformOpt = None,
) -> None:
    """Drive the simulated platform back and forth at 15 RPM over its serial port, with a live status."""
    from drivers.demo import run_demo
    from supervisor.config import load_platform

    raise SystemExit(run_demo(load_platform(platform), platform_path=platform, scenario_path=scenario,
                              duration_s=duration))


@app.command("evaluate")
def evaluate_cmd(
    scenarios: Annotated[list[Path], typer.Argument(help="Scenario files or directories of them.")],
    protocol: Annotated[Path | None, typer.Option("--protocol", help="Trajectory protocol for every scenario "
                                                  "(default: the scenario's own, else paper-15rpm).")] = None,
    platform: PlatformOpt = None,
    json_out: JsonOpt = False,
) -> None:
    """Run scenarios in one process (simulated platform + the live cores), deterministic and fast: RMSE."""
    from supervisor.config import load_platform
    from supervisor.evaluation import evaluate
    from supervisor.evaluation_report import render_evaluation
    from supervisor.paths import DEFAULT_PROTOCOL

    result = evaluate(load_platform(platform), scenarios, protocol, DEFAULT_PROTOCOL)
    if json_out:
        _emit_json(result)
    else:
        render_evaluation(result)


def main() -> None:
    """Console entry point: run the app, turning UserInputError into one line and exit code 2."""
    from typer import Abort
    from typer._click.exceptions import NoArgsIsHelpError, UsageError

    try:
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
