"""`python -m adapter COMMAND ...`: the offline tools, one subcommand each.

One error boundary for all of them: the adapter's own errors (adapter.errors.user_errors:
a corrupt checkpoint, a missing data set, a setting out of range) end as one line
`error: ...` on stderr and exit status 1; any other exception is a bug and keeps its
traceback."""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "demo": ("adapter.demo", "DetNet on a real stereo pair, per-view and fused joints"),
    "pretrain": ("adapter.pretrain", "single-view supervised pre-training of DetNet"),
    "distill": ("adapter.distill", "fine-tune DetNet on real crops labelled by MediaPipe Hands (2D + fused 3D)"),
    "adapt": ("adapter.adapt", "S2DHand: adapt a pre-trained DetNet to one camera pair, no labels"),
    "experiments": ("adapter.experiments", "the paper's tables on the synthetic headsets, resumable"),
    "study": ("adapter.study", "Fig. 6 / Fig. 7: initial R against N, pseudo-label error with and without RGR"),
    "evaluate": ("adapter.evaluate", "Mono-M / Dual-M per camera pair on headset test splits"),
    "worker": ("adapter.worker", "re-adaptation jobs: claim one from the job store, adapt, export, check"),
    "check": ("adapter.check", "the label-free check of a re-adapted model against the R-reinitialised baseline"),
    "readout": ("adapter.checkpoint", "set how a checkpoint's DetNet reads joints from its maps (weighted, argmax)"),
    "export": ("adapter.export.cli", "a model bundle: DetNet + R as one dual-view ONNX graph, parity-checked"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in COMMANDS:
        print("usage: python -m adapter {" + ",".join(COMMANDS) + "} [options]")
        for name, (_, help_) in COMMANDS.items():
            print(f"  {name:<10} {help_}")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    from adapter.errors import user_errors

    module = importlib.import_module(COMMANDS[argv[0]][0])
    try:
        return module.main(argv[1:])
    except user_errors() as exc:
        print("error: " + " ".join(str(exc).split()), file=sys.stderr)  # one line, whatever the message
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
