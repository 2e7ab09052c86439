"""The ``magrehab`` console entry point: a composed replay is dispatched before typer is imported.

Why: app/cli.py builds the typer app at import (typer, click, rich: ~0.1 s of every start), a real part of a
one-minute ``replay --speed max``. ``replay`` goes to its argparse fast path (app/replay_cli.py) from here, with
cli.py's rule for user errors (one line, exit 2); everything else, ``replay --help`` and any flag the fast path
does not take included, goes to app/cli.py's ``main``.
"""

from __future__ import annotations

import sys


def main() -> None:
    if sys.argv[1:2] == ["replay"]:
        from magrehab.app.replay_cli import replay_fast_path
        from magrehab.contracts.errors import UserInputError

        try:
            replay_fast_path(sys.argv[2:])  # SystemExit with the replay's code when it ran
        except UserInputError as e:
            sys.stderr.write(f"magrehab: error: {e}\n")
            raise SystemExit(e.exit_code) from None
        except KeyboardInterrupt:
            sys.stderr.write("magrehab: interrupted\n")
            raise SystemExit(130) from None
    from magrehab.app.cli import main as cli_main

    cli_main()


if __name__ == "__main__":
    main()
