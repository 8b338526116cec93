"""Settings of the DreamerV3 baseline: ``DreamerConfig`` and the ``tiny_config`` test preset."""

from __future__ import annotations

import dataclasses

_POSITIVE_INTS = (
    "num_outer_steps",
    "trajectories_per_step",
    "eval_episodes",
    "buffer_capacity",
    "batch_size",
    "batch_length",
    "deter",
    "hidden",
    "stoch",
    "classes",
    "blocks",
    "units",
    "encoder_layers",
    "decoder_layers",
    "reward_layers",
    "cont_layers",
    "policy_layers",
    "value_layers",
    "imag_length",
)
_POSITIVE_FLOATS = ("train_ratio", "learning_rate", "horizon", "retnorm_limit", "max_std")
_NONNEGATIVE_FLOATS = (
    "free_nats",
    "agc",
    "eps",
    "actent",
    "slowreg",
    "scale_rec",
    "scale_rew",
    "scale_con",
    "scale_dyn",
    "scale_rep",
    "scale_policy",
    "scale_value",
    "scale_repval",
    "policy_outscale",
    "min_std",
)
_UNIT_INTERVAL = ("unimix", "beta1", "beta2")  # [0, 1)
_RATES = ("lam", "slow_rate", "retnorm_rate")  # (0, 1]
REPLAYS = ("chunks", "episodes")  # how replayed sequences are cut (DreamerConfig.replay)


@dataclasses.dataclass(frozen=True)
class DreamerConfig:
    """Settings of one DreamerV3 run; defaults are our small preset for 1- to 6-dim tasks.

    The algorithm's constants are the official defaults (``dreamerv3/configs.yaml``:
    loss scales ``dyn 1, rep 0.1, rec/rew/con/policy/value 1, repval 0.3``;
    1 free nat; 1% unimix; RMSNorm and SiLU; imagination horizon 15;
    ``horizon 333`` (discount ``1 - 1/333``); lambda 0.95; actor entropy
    ``3e-4``; slow critic EMA rate 0.02 with regularizer weight 1; return
    normalization by an EMA (rate 0.01) of the 5th-95th percentile range,
    divided by ``max(1, range)``; policy ``N(tanh m, 0.9 sigmoid(s + 2) + 0.1)``
    with output scale 0.01; zero-initialized reward and critic outputs over
    255 ``symexp`` bins; optimizer ``agc 0.3, eps 1e-20, beta1 0.9, beta2
    0.999``, 1000 warm-up steps; continuation targets scaled by the discount
    (``contdisc``); imagination from every posterior state of the batch;
    replay value loss with gradients into the world model).

    Values that differ from the official defaults (our choices):

    * network sizes: ``deter 256`` (official 8192), ``hidden 64`` (1024),
      ``stoch 16`` (32), ``classes 8`` (64), ``units 64`` (1024), ``blocks 8``
      (8): our observations have 2 to 6 numbers, and the official ``size1m``
      preset for proprioceptive control (``deter 512, hidden 64, classes 4,
      units 64``) is already far larger than these tasks need; halving
      ``deter`` again keeps an update affordable on a CPU.
    * ``batch_length 32`` (64): the tasks' episodes have about 100 steps; a
      shorter sequence halves the cost of an update.
    * ``learning_rate 1e-4`` (4e-5) and ``warmup 100`` (1000): our runs make
      a few thousand updates, not millions; 4e-5 with 1000 warm-up steps
      would spend much of a run warming up. ``1e-4`` is the world-model rate
      of the DreamerV3 paper's first version.
    * ``train_ratio 256`` (official 32; 1024 for DMC proprio): replayed steps
      per environment step, here half an update per step
      (``256 / (16 * 32)``); a sample-efficiency choice bounded by CPU time.
    * ``buffer_capacity 1000`` episodes (5e6 steps): everything our runs
      collect fits.
    * ``replay "chunks"``: sequences of ``batch_length`` steps start at a
      uniformly random step of a uniformly random episode and run on into
      the next stored episode (whose ``is_first`` resets the state); each
      sequence starts from the zero state, flagged ``is_first`` (as v1 does),
      instead of the 2024 release's ``replay_context`` latents stored with
      the data. On 50- to 100-step episodes most of these forced starts fall
      mid-episode, so the model learns resets from states no episode starts
      in. ``replay "episodes"`` (our option, not yet measured on the
      benchmark tasks) replays whole episodes from their true start instead:
      ``is_first`` only at step 0, ``max(1, round(batch_size * batch_length
      / (T + 1)))`` episodes per update, about the steps of a chunk batch,
      and the same number of updates.
    * evaluation uses the policy's mean action (the issue asks for a
      deterministic policy); the official agent samples in evaluation too.
    * ``trajectories_per_step`` episodes are collected per outer step, side
      by side (``jax.vmap``), not by 16 asynchronous environments.
    * float32 computation (official: bfloat16 activations), the library's
      default dtype.

    Measured with these defaults (``num_outer_steps=60``, seed 0) on fully
    observed pendulum (``envs.make("pendulum", obs_noise=1e-6)``): the
    deterministic return rose from about random (12.7) to 65-80 after 3000
    environment steps and to 99.0 (of 100; 32 episodes) after 6000 steps and
    3000 updates, about 45 minutes on two CPU cores.

    Attributes:
      num_outer_steps: outer steps of ``train``.
      trajectories_per_step: real episodes collected per outer step.
      eval_episodes: deterministic evaluation episodes per outer step.
      buffer_capacity: episodes kept in replay (oldest overwritten).
      batch_size, batch_length: replayed sequences per update and their length.
      replay: ``"chunks"`` (sequences of ``batch_length`` steps from random
        steps) or ``"episodes"`` (whole episodes from their start; see above).
      train_ratio: replayed steps per environment step; an outer step makes
        ``floor`` of the accumulated ``env_steps * train_ratio / (batch_size *
        batch_length)`` minus the updates already made.
      deter, hidden, stoch, classes, blocks: the RSSM (block-GRU state size,
        hidden width, categorical latents and their classes, GRU blocks).
      units: width of every MLP (encoder, decoder, heads, actor, critic).
      encoder_layers, decoder_layers, reward_layers, cont_layers, policy_layers, value_layers: MLP depths.
      bins: twohot bins of the reward head and critic.
      unimix: uniform mixture of the latent categoricals.
      free_nats: the floor of each KL term.
      scale_rec, scale_rew, scale_con, scale_dyn, scale_rep, scale_policy, scale_value, scale_repval: loss
        scales (official: dyn 1, rep 0.1, repval 0.3, the others 1).
      learning_rate, agc, eps, beta1, beta2, warmup: the optimizer.
      imag_length: imagination horizon.
      horizon: the discount is ``1 - 1 / horizon``.
      lam: lambda of the returns.
      actent: actor entropy bonus.
      slowreg: weight of the slow critic regularizer.
      slow_rate: EMA rate of the slow critic (per update).
      retnorm_rate, retnorm_limit, perc_low, perc_high: return normalization.
      min_std, max_std, policy_outscale: the policy head.
    """

    num_outer_steps: int = 20
    trajectories_per_step: int = 1
    eval_episodes: int = 4
    buffer_capacity: int = 1000
    batch_size: int = 16
    batch_length: int = 32
    replay: str = "chunks"
    train_ratio: float = 256.0
    # Networks.
    deter: int = 256
    hidden: int = 64
    stoch: int = 16
    classes: int = 8
    blocks: int = 8
    units: int = 64
    encoder_layers: int = 3
    decoder_layers: int = 3
    reward_layers: int = 1
    cont_layers: int = 1
    policy_layers: int = 3
    value_layers: int = 3
    bins: int = 255
    unimix: float = 0.01
    free_nats: float = 1.0
    # Loss scales.
    scale_rec: float = 1.0
    scale_rew: float = 1.0
    scale_con: float = 1.0
    scale_dyn: float = 1.0
    scale_rep: float = 0.1
    scale_policy: float = 1.0
    scale_value: float = 1.0
    scale_repval: float = 0.3
    # Optimizer.
    learning_rate: float = 1e-4
    agc: float = 0.3
    eps: float = 1e-20
    beta1: float = 0.9
    beta2: float = 0.999
    warmup: int = 100
    # Actor-critic.
    imag_length: int = 15
    horizon: float = 333.0
    lam: float = 0.95
    actent: float = 3e-4
    slowreg: float = 1.0
    slow_rate: float = 0.02
    retnorm_rate: float = 0.01
    retnorm_limit: float = 1.0
    perc_low: float = 5.0
    perc_high: float = 95.0
    min_std: float = 0.1
    max_std: float = 1.0
    policy_outscale: float = 0.01

    def __post_init__(self):
        for name in _POSITIVE_INTS:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"DreamerConfig.{name} must be a positive int, got {value!r}")
        for name in ("bins",):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 2:
                raise ValueError(f"DreamerConfig.{name} must be an int >= 2, got {value!r}")
        if not isinstance(self.warmup, int) or isinstance(self.warmup, bool) or self.warmup < 0:
            raise ValueError(f"DreamerConfig.warmup must be an int >= 0, got {self.warmup!r}")
        for names, ok, what in (
            (_POSITIVE_FLOATS, lambda v: v > 0, "> 0"),
            (_NONNEGATIVE_FLOATS, lambda v: v >= 0, ">= 0"),
            (_UNIT_INTERVAL, lambda v: 0 <= v < 1, "in [0, 1)"),
            (_RATES, lambda v: 0 < v <= 1, "in (0, 1]"),
        ):
            for name in names:
                value = getattr(self, name)
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not ok(value):
                    raise ValueError(f"DreamerConfig.{name} must be a number {what}, got {value!r}")
        if self.replay not in REPLAYS:
            raise ValueError(f"DreamerConfig.replay must be one of {REPLAYS}, got {self.replay!r}")
        if self.batch_length < 2:
            raise ValueError(f"DreamerConfig.batch_length must be >= 2, got {self.batch_length}")
        if self.horizon <= 1:
            raise ValueError(f"DreamerConfig.horizon must be > 1 (discount 1 - 1/horizon), got {self.horizon}")
        if self.deter % self.blocks:
            raise ValueError(f"DreamerConfig.deter ({self.deter}) must be divisible by blocks ({self.blocks})")
        if not 0 <= self.perc_low < self.perc_high <= 100:
            raise ValueError(
                f"DreamerConfig.perc_low and perc_high must satisfy 0 <= perc_low < perc_high <= 100, "
                f"got {self.perc_low} and {self.perc_high}"
            )
        if not 0 < self.min_std <= self.max_std:
            raise ValueError(
                f"DreamerConfig.min_std must be in (0, max_std], got {self.min_std} (max_std {self.max_std})"
            )

    @property
    def discount(self) -> float:
        """``1 - 1 / horizon``."""
        return 1.0 - 1.0 / self.horizon


def tiny_config(**overrides) -> DreamerConfig:
    """A seconds-to-compile preset for tests, after the official ``debug`` one.

    As ``debug``: ``bins 5``, every MLP one layer of 8 units, ``stoch 2``,
    ``classes 4``, ``deter 8``; ours: ``hidden 4`` (debug: 3), ``blocks 2``
    (4), ``batch_size 4`` (8), ``batch_length 8`` (10), ``train_ratio 8``
    (as debug), 2 outer steps of 1 episode, 2 evaluation episodes, and a
    warm-up of 0 steps (so that the few updates move the parameters).

    Args:
      **overrides: fields to change.
    """
    values = dict(
        num_outer_steps=2,
        trajectories_per_step=1,
        eval_episodes=2,
        buffer_capacity=8,
        batch_size=4,
        batch_length=8,
        train_ratio=8.0,
        deter=8,
        hidden=4,
        stoch=2,
        classes=4,
        blocks=2,
        units=8,
        encoder_layers=1,
        decoder_layers=1,
        reward_layers=1,
        cont_layers=1,
        policy_layers=1,
        value_layers=1,
        bins=5,
        warmup=0,
    )
    values.update(overrides)
    return DreamerConfig(**values)
