"""The training half: collecting frames, the VAE, the PPO agent and its training loop."""
