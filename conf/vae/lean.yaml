# The default VAE: the thesis's architecture (4 stride-2 convs, a fully connected layer, 95-d mean and
# log-variance heads) at half its conv widths and half its hidden layer (conv multiply-adds fall with the
# square of the widths: about a quarter of the thesis's edge cost). `vae=thesis` gives the thesis widths.
# Why these values: docs/training-history.md.
latent_dim: 95
# Training epochs over the frames (the thesis trained 10).
epochs: 20
batch_size: 64
lr: 0.0001
kl_weight: 1.0
val_fraction: 0.1
seed: 0
num_threads: 2
grid_images: 8
channels: [16, 32, 64, 128]
hidden: 512
# Each pixel's squared error is weighted by (its class's share of the training pixels) ** -power,
# normalised so that the mean pixel weight stays 1; 0 is plain MSE (the thesis's). Rare classes (cars,
# lane markings) weigh more. A run's shares and weights: metrics/train_vae.json (pixel_share_*, pixel_weight_*).
class_weight_power: 0.5
