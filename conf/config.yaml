# Root of the Hydra composition. DVC (`dvc exp run`, hydra.enabled) and `python -m edgedrive compose`
# compose this into params.yaml; `dvc repro` reads the committed params.yaml as is.
defaults:
  - env: racetrack
  - collect: explore
  - vae: thesis
  - ppo: thesis
  - tracking: local
  - paths: default
  - _self_
  - experiment: default

experiment_name: default
