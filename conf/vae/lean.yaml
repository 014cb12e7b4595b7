# The default VAE: the thesis's architecture (4 stride-2 convs, a fully connected layer, 95-d mean and
# log-variance heads) at half its conv widths and half its hidden layer. Why: on the emulated Pi the
# thesis widths cost 296 ms per fp32 frame (conv MACs fall with the square of the widths, so these are
# about a quarter), which made edge_eval alone 45 min of a 2 h default `dvc repro`; issue 4 asks for the
# whole DAG in 60 min. 5-class semantic frames need little capacity; `vae=thesis` gives the thesis widths.
latent_dim: 95
# 20 epochs, not the thesis's 10: at 10 the validation error was still falling (0.0149 → 0.0133 over the
# last 5), and an epoch costs about 23 s here.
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
# Pixel weight ∝ class share ** -0.5 (normalised: the mean pixel weight stays 1). Why: cars are 0.15 % of
# the pixels and lane markings 6 %; with plain MSE (the thesis's, power 0) the 10-epoch VAE drew the road
# but dropped the cars and the dashed centre line (reports/vae_reconstructions.png), which the agent
# needs to see. 0.5 weighs a car pixel about 16x, a lane marking 2.4x, off-road 0.7x.
class_weight_power: 0.5
