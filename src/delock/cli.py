"""The `delock` command line: thin dispatch from a sub-command to a typed dataclass config.

Each command is registered as "module:ConfigClass:function"; tyro builds the flags from the
frozen config dataclass and the function receives the parsed config. Imports are lazy so that
`delock --help` stays fast.
"""

from __future__ import annotations

import importlib
import sys

from delock import __version__

# name -> (target, one-line help). Multi-word names are nested commands ("data generate").
COMMANDS: dict[str, tuple[str, str]] = {
    "sample": ("delock.smoke:SmokeConfig:run", "smoke run of the flow sampler with CPG on a toy field"),
    "pretrain": ("delock.pretrain:PretrainConfig:run", "pre-train the tiny generalist on the suite's broad data"),
    "posttrain": ("delock.posttrain:PosttrainConfig:run", "post-train the generalist on one task with one recipe"),
    "diagnose": ("delock.diagnostics:DiagnoseConfig:run", "per-phase (reach/grasp/carry) direction cosine against the expert"),
    "eval": ("delock.evaluate:EvalRunConfig:run", "evaluate a post-trained run on the test seeds"),
    "quality": ("delock.evaluate:QualityConfig:quality", "the generalist on every prompt of every task (the quality bar)"),
    "generalize": ("delock.generalize:GeneralizeConfig:run",
                   "grounding beyond the benchmark's scenes: every attribute, every value pair, confusion matrices"),
    "serve": ("delock.serve.server:ServeConfig:run", "serve a checkpoint to OpenPI clients (websocket, CPG server-side)"),
    "reproduce": ("delock.reproduce:ReproduceConfig:run", "every recipe on every task: tables, results.json, figures"),
    "publish": ("delock.publish:PublishConfig:run",
                "copy a reproduce run's tables, JSON and figures (no checkpoints) into docs/results/<name>, with provenance"),
    "data generate": ("delock.demos:GenerateConfig:run", "write expert demos: --task T2 --episodes 100, or --pretrain N"),
    "data export-lerobot": ("delock.backends.lerobot.data:ExportConfig:run_export",
                            "write a demo dataset as a LeRobotDataset v3 (needs delock[lerobot])"),
    "lerobot posttrain": ("delock.lerobot_posttrain:LerobotPosttrainConfig:run",
                          "a recipe on a LeRobot pi0.5/pi0/SmolVLA checkpoint + LeRobotDataset (needs delock[lerobot])"),
    "lerobot memory": ("delock.backends.lerobot.memory:MemoryConfig:run",
                       "estimated peak memory of a LeRobot post-training step (needs delock[lerobot]; no download)"),
    "suite show": ("delock.suites.tabletop.show:ShowConfig:run", "render a task's first frames (both cameras) and an expert GIF"),
    "analyze attention": ("delock.analysis.commands:AttentionConfig:attention",
                          "prompt-token attention on image patches, two prompts side by side, mass on the instructed object"),
    "analyze replay": ("delock.analysis.commands:ReplayConfig:counterfactual",
                       "counterfactual replay: a guided rollout's observations re-sampled without CPG / other w"),
    "analyze meter": ("delock.analysis.commands:MeterConfig:meter",
                      "lock-in meter (offline): chunk shift toward the novel goal when only the prompt changes"),
    "analyze results": ("delock.analysis.commands:ResultsConfig:results",
                        "the analysis figures, probes table and meter-vs-success data of a reproduce run"),
    "probe": ("delock.analysis.commands:ProbeConfig:probe",
              "the appendix probes: invalid prompt, novel object by name, unseen objects"),
}


def _pop_suite(argv: list[str]) -> tuple[str | None, list[str]]:
    """Split `--suite X` (or `--suite=X`) off the flags."""
    for k, a in enumerate(argv):
        if a == "--suite" and k + 1 < len(argv):
            return argv[k + 1], argv[:k] + argv[k + 2:]
        if a.startswith("--suite="):
            return a.split("=", 1)[1], argv[:k] + argv[k + 1:]
    return None, argv


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = [
        f"delock {__version__}: keep a VLA steerable after low-data post-training",
        "",
        "usage: delock <command> [flags]     (delock <command> --help for its flags)",
        "",
        "commands:",
    ]
    lines += [f"  {name.ljust(width)}  {desc}" for name, (_, desc) in sorted(COMMANDS.items())]
    lines += ["", "  --version  print the version", "  --help     this message"]
    return "\n".join(lines)


def _group_usage(group: str) -> str:
    """The sub-commands of a command group (`delock analyze --help`)."""
    members = {n: d for n, (_, d) in COMMANDS.items() if n.split()[0] == group and " " in n}
    width = max(len(n) for n in members)
    lines = [f"usage: delock {group} <command> [flags]     (delock {group} <command> --help for its flags)", "",
             "commands:"]
    return "\n".join(lines + [f"  {n.ljust(width)}  {d}" for n, d in sorted(members.items())])


def _resolve(argv: list[str]) -> tuple[str, list[str]] | None:
    """Longest registered command name that prefixes argv."""
    for n_words in (2, 1):
        name = " ".join(argv[:n_words])
        if len(argv) >= n_words and name in COMMANDS:
            return name, argv[n_words:]
    return None


def main(argv: list[str] | None = None) -> None:
    import tyro

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return
    if argv[0] == "--version":
        print(f"delock {__version__}")
        return
    found = _resolve(argv)
    groups = {n.split()[0] for n in COMMANDS if " " in n}
    if found is None and argv[0] in groups:  # `delock analyze` / `delock analyze --help`
        asked = argv[1:2] in (["-h"], ["--help"])
        print(_group_usage(argv[0]), file=sys.stdout if asked else sys.stderr)
        if asked:
            return
        raise SystemExit(2)
    if found is None:
        print(f"delock: unknown command {' '.join(argv[:2])!r}\n\n{_usage()}", file=sys.stderr)
        raise SystemExit(2)
    name, rest = found
    target = COMMANDS[name][0]
    suite, rest = _pop_suite(rest)
    if suite is not None:
        from delock.suites.registry import get_suite

        try:
            commands = get_suite(suite).commands
        except ValueError as err:
            print(f"delock {name}: {err}", file=sys.stderr)
            raise SystemExit(2) from None
        if name in commands:  # a suite's own implementation, e.g. `delock suite show --suite libero T5`
            target = commands[name]
        else:
            rest = ["--suite", suite, *rest]
    module_name, config_name, func_name = target.split(":")
    module = importlib.import_module(module_name)
    config = tyro.cli(getattr(module, config_name), args=rest, prog=f"delock {name}",
                      description=COMMANDS[name][1])
    getattr(module, func_name)(config)


if __name__ == "__main__":
    main()
