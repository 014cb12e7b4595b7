# The default VAE: the thesis's architecture (4 stride-2 convs, a fully connected layer, 95-d mean and
# log-variance heads) at half its conv widths and half its hidden layer. Why: on the emulated Pi the
# thesis widths cost 296 ms per fp32 frame (conv MACs fall with the square of the widths, so these are
# about a quarter), which made edge_eval alone 45 min of a 2 h default `dvc repro`; issue 4 asks for the
# whole DAG in 60 min. 5-class semantic frames need little capacity; `vae=thesis` gives the thesis widths.
latent_dim: 95
epochs: 10
batch_size: 64
lr: 0.0001
kl_weight: 1.0
val_fraction: 0.1
seed: 0
num_threads: 2
grid_images: 8
channels: [16, 32, 64, 128]
hidden: 512
