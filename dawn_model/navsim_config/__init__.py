"""Hydra configs for NAVSIM's scripts: add `'hydra.searchpath=[pkg://dawn_model.navsim_config]'` to a
NAVSIM command and pick the agent with `agent=dawn_agent` (see `dawn_model.navsim_agent`)."""
