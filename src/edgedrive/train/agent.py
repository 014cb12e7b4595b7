"""The agent's parts shared by training, export and evaluation: the 100-d state built from a frame's VAE
latent and the navigation features, and the actor / critic networks on it."""

from __future__ import annotations

import torch
from torch import nn

from edgedrive.core.config import PpoConfig

NAV_DIM = 5


class StateBuilder(nn.Module):
    """State = clip(latent, ±latent_clip) ++ (nav − nav_center) / nav_scale. The thesis clipped the latent
    because large values made the actor emit NaN; the nav features are standardised (observation
    normalisation) so that each one varies about as much as a latent component."""

    def __init__(self, latent_clip: float, nav_scale: list[float], nav_center: list[float] | None = None) -> None:
        super().__init__()
        self.latent_clip = float(latent_clip)
        self.register_buffer("nav_scale", torch.tensor(nav_scale, dtype=torch.float32))
        center = [0.0] * len(nav_scale) if nav_center is None else nav_center
        self.register_buffer("nav_center", torch.tensor(center, dtype=torch.float32))

    @classmethod
    def from_config(cls, p: PpoConfig) -> "StateBuilder":
        return cls(p.latent_clip, list(p.nav_scale), list(p.nav_center))

    def normalise(self, nav: torch.Tensor) -> torch.Tensor:
        return (nav - self.nav_center) / self.nav_scale

    def forward(self, latent: torch.Tensor, nav: torch.Tensor) -> torch.Tensor:
        return torch.cat([latent.clamp(-self.latent_clip, self.latent_clip), self.normalise(nav)], dim=-1)


def mlp(in_dim: int, hidden: list[int], out_dim: int) -> nn.Sequential:
    """Tanh MLP (the thesis's code base uses 500-300-100 Tanh layers)."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.Tanh()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class ActorMean(nn.Module):
    """State → action mean in [-1, 1] (throttle, steer)."""

    def __init__(self, state_dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.net = mlp(state_dim, hidden, 2)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(state))


class Critic(nn.Module):
    """State → value."""

    def __init__(self, state_dim: int, hidden: list[int]) -> None:
        super().__init__()
        self.net = mlp(state_dim, hidden, 1)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(state)


class FixedScale(nn.Module):
    """The exploration std: not learned, set from the thesis's schedule. A buffer, so the collector's
    weight sync carries it to the worker processes."""

    def __init__(self, sigma: float) -> None:
        super().__init__()
        self.register_buffer("sigma", torch.tensor(float(sigma)))

    def forward(self, loc: torch.Tensor) -> torch.Tensor:
        return self.sigma.expand_as(loc).clone()

    def set(self, sigma: float) -> None:
        self.sigma.fill_(float(sigma))


def state_dim(latent_dim: int) -> int:
    return latent_dim + NAV_DIM


def build_networks(cfg: PpoConfig, latent_dim: int) -> tuple[ActorMean, Critic]:
    dim = state_dim(latent_dim)
    return ActorMean(dim, list(cfg.actor_hidden)), Critic(dim, list(cfg.critic_hidden))
