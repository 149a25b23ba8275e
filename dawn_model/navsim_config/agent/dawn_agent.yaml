# DAWN as a NAVSIM agent: front camera over the 4 history frames, 8 poses over 4 s.
# Use with NAVSIM's scripts: 'hydra.searchpath=[pkg://dawn_model.navsim_config]' agent=dawn_agent
#   agent.checkpoint_path=runs/stage4
_target_: dawn_model.navsim_agent.DawnNavsimAgent
_convert_: 'all'

checkpoint_path: ???  # a DAWN run folder (its final checkpoint) or checkpoint folder
device: null          # null: the GPU if there is one, else the CPU
rounds: null          # interactive rounds K; null: the model's configuration
seed: 0               # seed of the diffusion noise (the same for every scene)
