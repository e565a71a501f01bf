r"""Exploration: the noise a multi-agent actor collects with, on its actions or its parameters.

Every module here is a :class:`~tensordict.nn.TensorDictModuleBase` meant to
follow the actor in a :class:`~tensordict.nn.TensorDictSequential`; it changes
``("agents", "action")`` only under ``ExplorationType.RANDOM`` (TorchRL's
default during collection) and is a no-op under
``set_exploration_type(ExplorationType.DETERMINISTIC)``. Its state (σ, counters)
lives in buffers, so ``state_dict()`` checkpoints it; annealing goes through
``step(frames)``; the current noise scale is exposed as ``sigma`` for logging. What a
module needs of the training loop it declares (:class:`ExplorationHooks`): an actor with
layer-norm hidden layers (``needs_layer_norm``), and a call after each round of
gradient steps (``after_update(buffer)``).

- ``"gaussian"``: :class:`GaussianNoise`, TorchRL's
  :class:`~torchrl.modules.AdditiveGaussianModule`,
  :math:`a = \mathrm{clip}(\mu(o) + \sigma_t \epsilon)`, with σ annealed
  linearly from ``sigma_init`` to ``sigma_end`` over ``annealing_num_steps`` frames.
- ``"ou"``: :class:`OrnsteinUhlenbeckNoise`, TorchRL's
  :class:`~torchrl.modules.OrnsteinUhlenbeckProcessModule` with the MADDPG
  defaults; the process restarts in every env whose ``is_init`` flag (from the
  :class:`~torchrl.envs.InitTracker` transform, ``[B, 1]`` at the root) is set.
- ``"param_noise"``: :class:`AdaptiveParamNoise` (Plappert et al. 2017).
- ``"none"``: :class:`NoExploration`.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import ReplayBuffer, TensorSpec
from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule
from torchrl.modules.models.multiagent import MultiAgentNetBase

from torchrl_safe_marl.modules.agent_mlp import AgentLayerNorm

__all__ = [
    "AdaptiveParamNoise",
    "EXPLORATION_KINDS",
    "ExplorationHooks",
    "GaussianNoise",
    "NoExploration",
    "OrnsteinUhlenbeckNoise",
    "make_exploration",
]

_NORM_LAYERS = (
    AgentLayerNorm,
    nn.LayerNorm,
    nn.GroupNorm,
    nn.modules.batchnorm._NormBase,
)


def _exploring() -> bool:
    return exploration_type() in (ExplorationType.RANDOM, None)


def _require(valid: bool, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``valid``: a parameter no noise process can use."""
    if not valid:
        raise ValueError(message)


class ExplorationHooks:
    """What an exploration module asks of the training loop, declared rather than guessed.

    ``needs_layer_norm``: the actor it follows must have layer-norm hidden layers (so
    that one parameter-noise σ suits every layer). :meth:`after_update` is called with
    the replay buffer after each round of gradient steps.
    """

    needs_layer_norm: ClassVar[bool] = False

    def after_update(self, buffer: ReplayBuffer) -> None:
        """Does nothing by default."""


def _anneal_(value: torch.Tensor, init: torch.Tensor, end: torch.Tensor, num_steps: int, frames):
    """``frames`` linear annealing steps from ``init`` towards ``end`` at once, in place."""
    value.copy_(torch.maximum(end, value - frames * (init - end) / num_steps))


class GaussianNoise(ExplorationHooks, AdditiveGaussianModule):
    r"""Additive Gaussian action noise with a linearly annealed σ.

    .. math::
        a = \mathrm{clip}(\mu(o) + \sigma_t \epsilon), \qquad \epsilon \sim \mathcal{N}(0, I),
        \qquad \sigma_t = \max(\sigma_\mathrm{end}, \sigma_\mathrm{init}
        - t (\sigma_\mathrm{init} - \sigma_\mathrm{end}) / T),

    with ``t`` the frames passed to :meth:`step` and ``T = annealing_num_steps``.
    This is TorchRL's :class:`~torchrl.modules.AdditiveGaussianModule`, whose
    ``step(frames)`` takes one Python iteration per frame; here it is one update.

    Args:
        spec (TensorSpec): the action spec, used to clip the noisy action.

    Keyword Args:
        sigma_init (float): initial σ. Defaults to ``0.1``.
        sigma_end (float): final σ. Defaults to ``sigma_init``.
        annealing_num_steps (int): frames over which σ is annealed. Defaults to ``1000``.
        action_key (NestedKey): the action. Defaults to ``("agents", "action")``.
        device (torch.device, optional): where the buffers live.

    Examples:
        >>> from torchrl.data import Bounded
        >>> noise = GaussianNoise(
        ...     Bounded(-1.0, 1.0, shape=(3, 2)), sigma_init=0.5, sigma_end=0.1, annealing_num_steps=100
        ... )
        >>> noise.step(50)
        >>> round(float(noise.sigma), 6)
        0.3
    """

    def __init__(
        self,
        spec: TensorSpec,
        *,
        sigma_init: float = 0.1,
        sigma_end: float | None = None,
        annealing_num_steps: int = 1000,
        action_key: NestedKey = ("agents", "action"),
        device: torch.device | None = None,
    ) -> None:
        sigma_end = sigma_init if sigma_end is None else sigma_end
        _require(
            sigma_init >= 0 and sigma_end >= 0,
            f"sigma_init and sigma_end must be at least 0, got {sigma_init} and {sigma_end}",
        )
        _require(
            annealing_num_steps > 0,
            f"annealing_num_steps must be positive, got {annealing_num_steps}",
        )
        super().__init__(
            spec,
            sigma_init=float(sigma_init),
            sigma_end=float(sigma_end),
            annealing_num_steps=annealing_num_steps,
            action_key=action_key,
            device=device,
        )

    def step(self, frames: int = 1) -> None:
        """Anneals σ by ``frames`` steps.

        Args:
            frames (int): number of frames since the last call. Defaults to ``1``.
        """
        _anneal_(self.sigma, self.sigma_init, self.sigma_end, self.annealing_num_steps, frames)


class NoExploration(ExplorationHooks, TensorDictModuleBase):
    """Leaves the action as the actor wrote it; ``step`` and ``sigma`` exist for a uniform training loop.

    Keyword Args:
        action_key (NestedKey): the action. Defaults to ``("agents", "action")``.
    """

    def __init__(self, *, action_key: NestedKey = ("agents", "action")) -> None:
        super().__init__()
        self.action_key = action_key
        self.in_keys = [action_key]
        self.out_keys = [action_key]
        self.register_buffer("sigma", torch.zeros(()))

    def step(self, frames: int = 1) -> None:
        """Does nothing."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


class OrnsteinUhlenbeckNoise(ExplorationHooks, OrnsteinUhlenbeckProcessModule):
    r"""Temporally correlated action noise, reset at every episode start.

    .. math::
        n_t = n_{t-1} + \theta (\mu - n_{t-1})\, dt + \sigma \sqrt{dt}\, W_t, \qquad
        a_t = \mathrm{clip}(\mu(o_t) + \epsilon_t n_t),

    (Uhlenbeck & Ornstein 1930; Lillicrap et al. 2015, §7, with ``dt = 1``),
    where :math:`\epsilon_t` is annealed linearly from ``eps_init`` to
    ``eps_end`` over ``annealing_num_steps`` frames by :meth:`step`. This is
    TorchRL's :class:`~torchrl.modules.OrnsteinUhlenbeckProcessModule` with
    θ = 0.15, σ = 0.3 (seed 003, §4.3) and no annealing by default, plus a
    ``sigma`` property. The noise :math:`n` and its step count travel in the
    tensordict (``"_ou_prev_noise"`` ``[B, N, A]``, ``"_ou_steps"`` ``[B, N]``);
    they are zeroed for the envs whose ``is_init`` flag is set, which a
    root-level ``[B, 1]`` flag of a multi-agent env does per env, for every agent.

    Args:
        spec (TensorSpec): the action spec, used to clip the noisy action.

    Keyword Args:
        theta (float): mean reversion θ. Defaults to ``0.15``.
        sigma (float): diffusion σ. Defaults to ``0.3``.
        dt (float): time step. Defaults to ``1.0``.
        mu (float): mean μ of the process. Defaults to ``0.0``.
        eps_init (float): initial scale ε. Defaults to ``1.0``.
        eps_end (float): final scale ε. Defaults to ``eps_init``.
        annealing_num_steps (int): frames over which ε is annealed. Defaults to ``1000``.
        action_key (NestedKey): the action. Defaults to ``("agents", "action")``.
        is_init_key (NestedKey): the episode-start flag. Defaults to ``"is_init"``.
        device (torch.device, optional): where the buffers live.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> ou = OrnsteinUhlenbeckNoise(Bounded(-1.0, 1.0, shape=(3, 2)))
        >>> td = TensorDict(
        ...     {"agents": {"action": torch.zeros(4, 3, 2)}, "is_init": torch.ones(4, 1, dtype=torch.bool)},
        ...     batch_size=[4],
        ... )
        >>> ou(td)["_ou_prev_noise"].shape
        torch.Size([4, 3, 2])
        >>> round(float(ou.sigma), 6)
        0.3
    """

    def __init__(
        self,
        spec: TensorSpec,
        *,
        theta: float = 0.15,
        sigma: float = 0.3,
        dt: float = 1.0,
        mu: float = 0.0,
        eps_init: float = 1.0,
        eps_end: float | None = None,
        annealing_num_steps: int = 1000,
        action_key: NestedKey = ("agents", "action"),
        is_init_key: NestedKey = "is_init",
        device: torch.device | None = None,
    ) -> None:
        eps_end = eps_init if eps_end is None else eps_end
        _require(theta > 0, f"theta must be positive (θ ≤ 0 never reverts to mu), got {theta}")
        _require(sigma >= 0, f"sigma must be at least 0, got {sigma}")
        _require(dt > 0, f"dt must be positive, got {dt}")
        _require(
            eps_init >= 0 and eps_end >= 0,
            f"eps_init and eps_end must be at least 0, got {eps_init} and {eps_end}",
        )
        _require(
            annealing_num_steps > 0,
            f"annealing_num_steps must be positive, got {annealing_num_steps}",
        )
        super().__init__(
            spec,
            eps_init=eps_init,
            eps_end=eps_end,
            annealing_num_steps=annealing_num_steps,
            theta=theta,
            mu=mu,
            sigma=sigma,
            dt=dt,
            action_key=action_key,
            is_init_key=is_init_key,
            device=device,
        )

    @property
    def sigma(self) -> torch.Tensor:
        """The current diffusion scale ε·σ."""
        return self.eps * self.ou.sigma

    def step(self, frames: int = 1) -> None:
        """Anneals ε by ``frames`` steps (one update, where TorchRL's loops over frames).

        Args:
            frames (int): number of frames since the last call. Defaults to ``1``.
        """
        _anneal_(self.eps, self.eps_init, self.eps_end, self.annealing_num_steps, frames)


class AdaptiveParamNoise(ExplorationHooks, TensorDictModuleBase):
    r"""Adaptive parameter-space noise (Plappert et al. 2017, arXiv 1706.01905).

    The action is taken by a perturbed copy of the actor,

    .. math::
        \tilde\theta = \theta + \mathcal{N}(0, \sigma^2 I), \qquad a = \mu_{\tilde\theta}(o),

    where every parameter is perturbed except those of normalization layers
    (the actor should have layer-norm hidden layers, ``make_actor(..., layer_norm=True)``,
    so that one σ suits every layer; §3 of the paper). σ is adapted so that the
    action-space distance

    .. math::
        d(\mu, \mu_{\tilde\theta}) = \sqrt{\mathbb{E}_o\big[(\mu_{\tilde\theta}(o) - \mu(o))^2\big]}

    tracks a target δ: :meth:`adapt` samples a fresh perturbation with the
    current σ, measures ``d`` on a batch of observations (e.g. from the replay
    buffer) and sets σ ← σ / α if d > δ else σ · α (OpenAI baselines'
    ``AdaptiveParamNoiseSpec``, α = 1.01).

    One network copy serves all envs, so a perturbation cannot be drawn per env.
    It is redrawn from the current actor parameters by :meth:`resample`, which is
    called automatically when any env of the input starts an episode (its
    ``is_init_key`` flag is set; with synchronous episodes, as in the MPE
    scenarios, that is every episode start), and every ``resample_interval``
    frames when that is given. The training loop may also call it. Between two
    resamples the perturbed actor does not follow the training updates.

    The clean actor is referenced, not owned: it is not part of this module's
    ``state_dict`` (the policy holding both saves it), which holds σ, the frame
    counters, the last measured distance and the perturbed parameters.

    Args:
        actor (TensorDictModuleBase): the deterministic actor whose copy is perturbed.

    Keyword Args:
        initial_stddev (float): initial σ. Defaults to ``0.1``.
        desired_action_stddev (float): target distance δ, in the units of the
            actor's output action. Defaults to ``0.2``.
        adoption_coefficient (float): α. Defaults to ``1.01``.
        resample_interval (int, optional): also resample every this many frames.
            Defaults to ``None``.
        action_key (NestedKey): the action written by the actor. Defaults to
            ``("agents", "action")``.
        is_init_key (NestedKey, optional): the episode-start flag; ``None``
            disables resampling on it. Defaults to ``"is_init"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictSequential
        >>> from torchrl_safe_marl.modules import make_actor
        >>> actor = make_actor(6, 2, n_agents=3, layer_norm=True)
        >>> noise = AdaptiveParamNoise(actor, initial_stddev=0.2)
        >>> policy = TensorDictSequential(actor, noise)
        >>> obs = TensorDict({("agents", "observation"): torch.randn(32, 3, 6)}, batch_size=[32])
        >>> policy(obs.clone())["agents", "action"].shape
        torch.Size([32, 3, 2])
        >>> distance = noise.adapt(obs)
        >>> bool(noise.sigma != 0.2)
        True
    """

    needs_layer_norm = True

    def __init__(
        self,
        actor: TensorDictModuleBase,
        *,
        initial_stddev: float = 0.1,
        desired_action_stddev: float = 0.2,
        adoption_coefficient: float = 1.01,
        resample_interval: int | None = None,
        action_key: NestedKey = ("agents", "action"),
        is_init_key: NestedKey | None = "is_init",
    ) -> None:
        _require(initial_stddev > 0, f"initial_stddev must be positive, got {initial_stddev}")
        _require(
            desired_action_stddev > 0,
            f"desired_action_stddev must be positive, got {desired_action_stddev}",
        )
        _require(
            adoption_coefficient > 1,
            f"adoption_coefficient must exceed 1 (σ is multiplied or divided by it), "
            f"got {adoption_coefficient}",
        )
        _require(
            resample_interval is None or resample_interval >= 1,
            f"resample_interval must be None or at least 1, got {resample_interval}",
        )
        super().__init__()
        self.__dict__["_actor"] = actor
        self.action_key = action_key
        self.is_init_key = is_init_key
        self.in_keys = list(actor.in_keys)
        if is_init_key is not None:
            self.in_keys.append(is_init_key)
        self.out_keys = list(actor.out_keys)
        self.desired_action_stddev = desired_action_stddev
        self.adoption_coefficient = adoption_coefficient
        self.resample_interval = resample_interval

        self.register_buffer("sigma", torch.tensor(float(initial_stddev)))
        self.register_buffer("frames", torch.zeros((), dtype=torch.long))
        self.register_buffer("frames_since_resample", torch.zeros((), dtype=torch.long))
        self.register_buffer("last_distance", torch.full((), float("nan")))

        params = TensorDict.from_module(actor)
        self._perturbed_keys = self._perturbable_keys(actor, params)
        self.perturbed_params = TensorDictParams(params.detach().clone(), no_convert=True)
        self.resample()

    @property
    def actor(self) -> TensorDictModuleBase:
        """The clean actor."""
        return self._actor

    @staticmethod
    def _perturbable_keys(actor: nn.Module, params: TensorDictBase) -> list[tuple[str, ...]]:
        """Keys of the trainable parameters that do not belong to a normalization layer."""
        keys = []
        for key, value in params.items(True, True):
            if not isinstance(value, nn.Parameter):
                continue
            key = key if isinstance(key, tuple) else (key,)
            owner: nn.Module | None = actor
            path = list(key[:-1])
            while path and owner is not None:
                name = path.pop(0)
                if isinstance(owner, MultiAgentNetBase) and name == "params":
                    # MultiAgentMLP keeps the layers' weights in `params` and the layers
                    # themselves, weightless, in `_empty_net`: TorchRL has no public name for it
                    owner = owner._empty_net
                else:
                    owner = dict(owner.named_children()).get(name)
            if not isinstance(owner, _NORM_LAYERS):
                keys.append(key)
        return keys

    def _perturb(self, sigma: torch.Tensor, out: TensorDictBase) -> TensorDictBase:
        """Writes θ + σ ε (θ for normalization layers) into ``out``."""
        clean = TensorDict.from_module(self._actor).detach()
        out.update_(clean)
        for key in self._perturbed_keys:
            value = out.get(key)
            value.add_(torch.randn_like(value) * sigma)
        return out

    @torch.no_grad()
    def resample(self) -> None:
        """Draws a new perturbation of the current actor parameters with the current σ."""
        self._perturb(self.sigma, self.perturbed_params)
        self.frames_since_resample.zero_()

    def step(self, frames: int = 1) -> None:
        """Does nothing: σ is adapted by :meth:`adapt`, not annealed."""

    def _perturbed_forward(self, tensordict: TensorDictBase, params: TensorDictBase):
        with params.to_module(self._actor, preserve_module_state=False):
            return self._actor(tensordict)

    @torch.no_grad()
    def after_update(self, buffer: ReplayBuffer) -> None:
        """Adapts σ on a fresh sample of the replay buffer (:meth:`adapt`)."""
        self.adapt(buffer.sample())

    def adapt(self, observations: TensorDictBase) -> torch.Tensor:
        r"""Adapts σ towards the target action-space distance δ.

        Args:
            observations (TensorDictBase): a batch holding the actor's in_keys,
                e.g. a replay-buffer sample.

        Returns:
            the measured distance :math:`d = \sqrt{\mathrm{mean}((\mu_{\tilde\theta}(o) - \mu(o))^2)}`.
        """
        td = observations.select(*self._actor.in_keys)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            clean = self._actor(td.copy()).get(self.action_key)
            candidate = self._perturb(self.sigma, self.perturbed_params.data.clone())
            perturbed = self._perturbed_forward(td.copy(), candidate).get(self.action_key)
        distance = (perturbed - clean).pow(2).mean().sqrt()
        if distance > self.desired_action_stddev:
            self.sigma.div_(self.adoption_coefficient)
        else:
            self.sigma.mul_(self.adoption_coefficient)
        self.last_distance.copy_(distance)
        return distance

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not _exploring():
            return tensordict
        frames = tensordict.numel()
        self.frames.add_(frames)
        self.frames_since_resample.add_(frames)
        is_init = None if self.is_init_key is None else tensordict.get(self.is_init_key, None)
        due = self.resample_interval is not None and (
            self.frames_since_resample.item() >= self.resample_interval
        )
        if due or (is_init is not None and bool(is_init.any())):
            self.resample()
        with torch.no_grad():
            return self._perturbed_forward(tensordict, self.perturbed_params)


def _gaussian(spec, *, actor=None, action_key, is_init_key=None, **kwargs):
    return GaussianNoise(spec, action_key=action_key, **kwargs)


def _ou(spec, *, actor=None, action_key, is_init_key="is_init", **kwargs):
    return OrnsteinUhlenbeckNoise(spec, action_key=action_key, is_init_key=is_init_key, **kwargs)


def _param_noise(spec, *, actor, action_key, is_init_key="is_init", **kwargs):
    return AdaptiveParamNoise(actor, action_key=action_key, is_init_key=is_init_key, **kwargs)


def _none(spec, *, actor=None, action_key, is_init_key=None, **kwargs):
    return NoExploration(action_key=action_key, **kwargs)


# kind: (class, builder from the action spec and the actor)
EXPLORATION_KINDS = {
    "gaussian": (GaussianNoise, _gaussian),
    "ou": (OrnsteinUhlenbeckNoise, _ou),
    "param_noise": (AdaptiveParamNoise, _param_noise),
    "none": (NoExploration, _none),
}


def exploration_class(kind: str) -> type[ExplorationHooks]:
    """The module class of ``kind``, to read what it declares before building it."""
    if kind not in EXPLORATION_KINDS:
        raise ValueError(
            f"Unknown exploration kind {kind!r}; known kinds are {sorted(EXPLORATION_KINDS)}."
        )
    return EXPLORATION_KINDS[kind][0]


def make_exploration(
    kind: str,
    actor: TensorDictModuleBase,
    action_spec: TensorSpec,
    *,
    action_key: NestedKey = ("agents", "action"),
    is_init_key: NestedKey = "is_init",
    **kwargs,
) -> TensorDictModuleBase:
    """Builds the exploration module to place after ``actor``.

    Args:
        kind (str): ``"gaussian"`` (``sigma_init``, ``sigma_end``,
            ``annealing_num_steps``; σ 0.1 constant by default), ``"ou"``
            (``theta``, ``sigma``, ``dt``, ``eps_init``, ``eps_end``, ...),
            ``"param_noise"`` (``initial_stddev``, ``desired_action_stddev``,
            ``adoption_coefficient``, ``resample_interval``) or ``"none"``.
        actor (TensorDictModuleBase): the actor (needed by ``"param_noise"``).
        action_spec (TensorSpec): the action spec, used to clip noisy actions.

    Keyword Args:
        action_key (NestedKey): the action. Defaults to ``("agents", "action")``.
        is_init_key (NestedKey): the episode-start flag of the
            :class:`~torchrl.envs.InitTracker` transform. Defaults to ``"is_init"``.
        **kwargs: passed to the module.

    Raises:
        ValueError: for an unknown ``kind``, or a parameter no noise process can use
            (a negative σ, OU's ``theta <= 0``, annealing over no frames, ...).

    Examples:
        >>> from tensordict.nn import TensorDictSequential
        >>> from torchrl.data import Bounded
        >>> from torchrl_safe_marl.modules import make_actor
        >>> actor = make_actor(6, 2, n_agents=3)
        >>> spec = Bounded(-1.0, 1.0, shape=(3, 2))
        >>> policy = TensorDictSequential(actor, make_exploration("ou", actor, spec))
    """
    exploration_class(kind)  # an unknown kind fails here
    return EXPLORATION_KINDS[kind][1](
        action_spec, actor=actor, action_key=action_key, is_init_key=is_init_key, **kwargs
    )
