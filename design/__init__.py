"""Gain design for the Ragnar robot: the report's journals, tuning, and the `ragnar` command.

Modules: `journals` (the test journals as data) <- `report` (simulate, measure, write) ->
`plots`, `draw` (figures from the report's data); `spec` (the tuning spec) <- `tune` (the
gradient-based design) <- `workflow` (`ragnar tune` / `ragnar sweep`, with `tune_plots`);
`cli` (the `ragnar` command) on top. Everything here imports `ragnar_jax`; only `cli` imports
`hil`, to hand it `ragnar hil`.
"""
