# The thesis's VAE as it was: its encoder widths (32-64-128-256 channels, 1024 hidden), 10 epochs and
# plain MSE (no class weighting). Select with `vae=thesis`.
latent_dim: 95
epochs: 10
batch_size: 64
lr: 0.0001
kl_weight: 1.0
val_fraction: 0.1
seed: 0
num_threads: 2
grid_images: 8
channels: [32, 64, 128, 256]
hidden: 1024
class_weight_power: 0.0
