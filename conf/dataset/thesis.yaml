# The thesis's 10 evaluation episodes with the fp32 model, sampled with σ = 0.2.
episodes: 10
sigma: 0.2
seed: 1234
