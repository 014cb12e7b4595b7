# The seed study (issue 4): `bash scripts/dev shell -c "dvc repro seeds/dvc.yaml"` trains these PPO seeds on
# the main pipeline's VAE, evaluates each like generate_dataset (dataset.episodes, σ dataset.sigma, the same
# episode seeds) and tabulates them with ppo.seed's own generate_dataset run: three seeds in all.
extra: [1, 2]
