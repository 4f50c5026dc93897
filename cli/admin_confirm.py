"""The question an operator answers before ``relearn``, ``relearn --undo`` or ``reset-numbering``.

Each shows what it will forget (every detector's phase, S_d and C_dd) and
asks on a terminal; a flagged asset (C_dd = 1) is shown loudly, as its fault
would become the baseline, and must be confirmed by typing its id.
``--yes`` skips the question; without a terminal and without ``--yes`` the
command refuses (exit 2) rather than wait on stdin. Used by
`gearwatch.cli.admin` (a running server) and `gearwatch.cli.admin_local`
(``--state``), which read the asset's row their own way.
"""

from __future__ import annotations

import argparse
import sys

from gearwatch.cli import status_view
from gearwatch.server.store_select import describe_spec

__all__ = ["confirm", "no_asset", "refuse_without_terminal"]


def refuse_without_terminal(command: str, args: argparse.Namespace) -> int | None:
    """Exit 2 unless ``--yes`` or stdin is a terminal (a script must never hang on a prompt)."""
    if args.yes or sys.stdin.isatty():
        return None
    state = getattr(args, "state", None)
    where = f"--state {describe_spec(state)}" if state is not None else f"--server {args.server}"
    print(
        f"gearwatch {command}: refusing to change asset {args.asset!r} without confirmation: "
        f"stdin is not a terminal. Check `gearwatch status {where}` and pass --yes to confirm",
        file=sys.stderr,
    )
    return 2


def _summary(row: status_view.AssetRow) -> tuple[list[str], list[str]]:
    """Lines showing each detector, and the detectors that flag the asset now (C_dd = 1)."""
    if row.detectors is None:
        return ["  (no baseline: it learns anew already)"], []
    lines, flagging = [], []
    for d in row.detectors:
        if d.phase == "learning":
            progress = "?" if d.learning_progress is None else f"{100 * d.learning_progress:.0f} %"
            lines.append(f"  {d.name:<20} learning ({progress})")
            continue
        cdd = "?" if d.cdd is None else str(d.cdd)
        s_d = "?" if d.threshold is None else f"{d.threshold:.4g}"
        lines.append(f"  {d.name:<20} {d.phase:<10} S_d={s_d:<10} C_dd={cdd}")
        if d.cdd == 1:
            flagging.append(d.name)
    return lines, flagging


def confirm(what: str, row: status_view.AssetRow, consequence: str) -> bool:
    """Show the asset's detectors and ask; a flagged asset must be confirmed by typing its id."""
    lines, flagging = _summary(row)
    err = sys.stderr
    print(f"{what} asset {row.asset!r}. Now:", file=err)
    for line in lines:
        print(line, file=err)
    print(consequence, file=err)
    if flagging:
        bar = "!" * 72
        print(
            f"{bar}\n!! {row.asset} IS FLAGGED NOW (C_dd = 1 from {', '.join(flagging)}).\n"
            "!! A relearn on a faulty gearbox learns the fault as its baseline and it is\n"
            "!! not flagged again. Relearn only after the repair.\n"
            f"{bar}",
            file=err,
        )
        prompt = f"Type the asset id ({row.asset}) to go ahead anyway: "
    else:
        prompt = "Go ahead? [y/N] "
    print(prompt, end="", file=err, flush=True)
    answer = sys.stdin.readline().strip()
    accepted = answer == row.asset if flagging else answer.lower() in ("y", "yes")
    if not accepted:
        print("Nothing changed.", file=err)
    return accepted


def no_asset(command: str, where: str, asset: str) -> int:
    """Say that ``where`` has no ``asset``; the exit status (1)."""
    print(f"gearwatch {command}: {where}: no asset {asset!r}", file=sys.stderr)
    return 1
