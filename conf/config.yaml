# Root of the Hydra composition. DVC (`dvc exp run`, hydra.enabled) and `python -m edgedrive compose`
# compose this into params.yaml; `dvc repro` reads the committed params.yaml as is.
defaults:
  - env: racetrack
  - collect: explore
  - vae: lean
  - ppo: thesis
  - export: onnx
  - dataset: thesis
  - quantize: ptq
  - edge: emulated_pi
  - edge_cost: pi4
  - pil: int8_lockstep
  - gates: default
  - seeds: three
  - tracking: local
  - paths: default
  - _self_
  - experiment: default

experiment_name: default
