"""Scenario files: the TOML document, its table models, checks, conversion and generators.

`formation.scenario.document` is the entry point (`load_scenario`, `parse_scenario`,
`Scenario`); `models` declares every table, `convert` turns a scenario into `agents.config`,
`graph` and `faults` check the formation graph and the ``[[faults]]`` table, `errors` formats
the problems, `overrides` and `toml_out` edit and write scenario files, `chain` generates chains.
"""
