"""The `topovla` command: one subcommand per pipeline stage.

Each stage module exposes `add_arguments(parser)` and `run(args)`; only the chosen one is imported, so
`topovla --help` stays fast and a stage's heavy imports (SAPIEN, torch models) load only when used.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "pipeline": ("topovla_ms.pipeline", "run the whole pipeline (collect -> ... -> evaluate), cached and resumable"),
    "evaluate": (
        "topovla_ms.evaluate",
        "closed-loop evaluation of methods (base, peek, peek-train, ours, ours-noprompt, ours-gt, oracle)",
    ),
    "llamafactory-recipe": (
        "topovla_ms.learners.vlm.llamafactory",
        "write a LLaMA-Factory training YAML with the paper's VLM settings",
    ),
    "hv-demo": ("topovla_ms.hv_demo", "compute h^v for the bundled example loops and print them"),
    "gallery": ("topovla_ms.gallery", "write example prompted observations (ours + PEEK) into docs/prompts"),
    "collect": ("topovla_ms.collect", "record scripted-oracle demonstrations into a dataset folder (D_nominal)"),
    "export": ("topovla_ms.data.export", "export a dataset folder to LeRobot v3.0 or LLaMA-Factory sharegpt"),
    "augment": (
        "topovla_ms.augment",
        "Algorithm 1: perturb pi_base rollouts, correct h^v mismatches, continue (D_corr, D_cont)",
    ),
    "train-vla": (
        "topovla_ms.train_vla",
        "train, resume or fine-tune a VLA (native flow-matching policy) on dataset folders",
    ),
    "train-vlm": (
        "topovla_ms.train_vlm",
        "train, resume or fine-tune the VLM (h^v + waypoint calls) on dataset folders",
    ),
    "eval-vlm": ("topovla_ms.vlm_eval", "VLM h^v accuracy on unseen configurations (Table II) and waypoint error"),
    "tables": (
        "topovla_ms.tables",
        "Tables I and II (mean, spread, pooled CI over pipeline seeds) from results/<task>/seed<k>/",
    ),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only `command`'s module is imported, so one stage's heavy or broken imports never
    break the others (or `topovla --help`)."""
    parser = argparse.ArgumentParser(prog="topovla", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if name == command:
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    if command is not None and command not in COMMANDS:
        print(f"topovla: unknown command {command!r}; commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except (FileNotFoundError, ValueError, KeyError) as e:  # bad input: a config, a flag, a missing file
        print(f"topovla {args.command}: error: {one_line(e)}", file=sys.stderr)
        return 2
    except OSError as e:  # the machine said no: permissions, a file where a folder should be, a full disk
        print(f"topovla {args.command}: error: {one_line(e)}", file=sys.stderr)
        return 1


def one_line(e: BaseException) -> str:
    """An expected error as one line that names the path it is about (OSError's `filename`)."""
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
        where = f"{e.filename}" + (f" -> {e.filename2}" if e.filename2 else "")
        text = f"{where}: {e.strerror}"
    elif isinstance(e, KeyError) and len(e.args) == 1 and isinstance(e.args[0], str):
        text = e.args[0]
    else:
        text = str(e) or type(e).__name__
    return text.strip()


if __name__ == "__main__":
    sys.exit(main())
