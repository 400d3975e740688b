"""A command line of subcommands, each `module.main(argv)` imported only when it runs.

Both `python -m slapjax` and `python -m data_pipeline` are such tables, so
`--help` stays instant and a heavy import (JAX, torch) happens only for the
command that needs it.
"""

from __future__ import annotations

import importlib
import sys


def dispatch(prog: str, commands: dict[str, tuple[str, str]], argv=None) -> int:
    """Runs `commands[argv[0]]` = (module, one-line help) with the remaining arguments."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        lines = [f"usage: {prog} <command> [options]", "", "commands:"]
        lines += [f"  {name:<10}{doc}" for name, (_, doc) in commands.items()]
        lines += ["", f"Run `{prog} <command> --help` for a command's options."]
        print("\n".join(lines))
        return 0
    name, rest = argv[0], argv[1:]
    if name not in commands:
        print(f"unknown command {name!r}; choose one of: {', '.join(commands)}", file=sys.stderr)
        return 2
    module_name = commands[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name and module_name.startswith(e.name):
            print(f"`{name}` is not built yet ({module_name} does not exist)", file=sys.stderr)
            return 1
        raise
    return int(module.main(rest) or 0)


def parse_shard(text: str) -> tuple[int, int]:
    """`--shard` "i/n" (1-based: shard i of n) -> (i, n); ValueError names the bad value."""
    try:
        i, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise ValueError(f"--shard must look like i/n (e.g. 1/4), got {text!r}") from None
    if not 1 <= i <= n:
        raise ValueError(f"--shard {i}/{n}: need 1 <= i <= n")
    return i, n
