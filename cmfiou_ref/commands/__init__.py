"""Sub-commands of `cmfiou-ref`, one module each (auto-discovered by cmfiou_ref.cli).

A module defines NAME (the sub-command), HELP (one line), `add_arguments(parser)` and
`run(args) -> int` (the exit status). Heavy imports go inside `run`, so `cmfiou-ref --help` stays fast.
"""
