"""`condo demo`: the whole continual loop on one machine (see docs/demo.md).

Modules: `run` (the steps), `services` (serve + worker child processes), `fleet` (simulated clients),
`report` (evaluation table, plots, HTML). Heavy imports happen inside functions.
"""
