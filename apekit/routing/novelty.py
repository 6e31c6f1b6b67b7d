"""Support-aware routing: decide with the learned router inside the support of its training
data, fall back to the rule expert outside it (beyond the paper).

A :class:`NoveltyScore` maps a sample to a scalar (higher = further from the training data);
:class:`SupportAwareRouter` calibrates a threshold on the source's validation split (a quantile
of the scores there) and overrides its inner router with the rule expert (the last candidate)
wherever the score exceeds it. Families:

- :class:`EmbeddingKNN`: mean distance of the scene embedding (``SceneFeatures.center``,
  standardised per dimension) to its k nearest training embeddings (single model);
- :class:`KinematicRange`: how far the centre agent's history kinematics (speed, acceleration,
  yaw rate, path length) lie outside the range seen in training, in training standard
  deviations (single model, model-free);
- :class:`EnsembleDisagreement`: the bootstrapped-variance statistic of N seeded deep experts;
- :class:`ForecastConsistency`: how far the deep expert's own forecast departs from the motion it
  was shown — the speed (``cons``) or velocity vector (``dcons``) its modes imply over the first
  second against the centre agent's noise-robust net history motion (single model, output
  space).

A support entry may join families with ``+`` (``"cons+bs"``): the sample is outside the support
when *any* of them exceeds its own calibrated threshold.
"""

from __future__ import annotations

import abc
from typing import Iterable, List, Optional, Tuple

import torch

from apekit.interfaces import SceneFeatures
from apekit.routing.base import Candidates, Router, RoutingDecision
from apekit.routing.set_fallback import SET_ONLY_SUFFIX
from apekit.typing import Batch


#: The calibration quantile of every support threshold (README, "Development protocol", item 11:
#: 0.99 with the set-level fallback, chosen on the development shifts; 0.95 before it).
DEFAULT_SUPPORT_QUANTILE = 0.99


class NoveltyScore(abc.ABC):
    """``score(features, batch, candidates=None) -> [B]``, higher = further outside the training
    data. ``candidates`` (the stacked predictions routing already made, when there are) lets a
    score read the experts' forecasts without running an expert again; it is passed only to
    scores that set ``reads_candidates = True``, so a subclass written as ``score(features,
    batch)`` keeps working."""

    name: str = ""
    reads_candidates: bool = False

    def fit(self, encoder, batches: Iterable[Batch]) -> "NoveltyScore":
        """Learn the reference set from training batches (``encoder(batch) -> SceneFeatures``)."""
        return self

    @abc.abstractmethod
    def score(self, features: Optional[SceneFeatures], batch: Batch,
              candidates: Optional[Candidates] = None) -> torch.Tensor:
        """``[B]`` float novelty scores (``candidates``: optional, see the class docstring)."""


class EmbeddingKNN(NoveltyScore):
    """Mean Euclidean distance to the ``k`` nearest training embeddings, each dimension
    standardised by the training mean and standard deviation (so the score is in training
    standard deviations). Reference: at most ``max_reference`` training embeddings (evenly
    strided when there are more)."""

    name = "knn"

    def __init__(self, k: int = 10, max_reference: int = 20000, chunk: int = 1024) -> None:
        self.k, self.max_reference, self.chunk = int(k), int(max_reference), int(chunk)
        self.reference: Optional[torch.Tensor] = None
        self.mean: Optional[torch.Tensor] = None
        self.std: Optional[torch.Tensor] = None

    @torch.no_grad()
    def fit(self, encoder, batches: Iterable[Batch]) -> "EmbeddingKNN":
        ref = torch.cat([encoder(b).center.detach().float().cpu() for b in batches])
        if ref.shape[0] > self.max_reference:
            ref = ref[torch.linspace(0, ref.shape[0] - 1, self.max_reference).long()]
        self.mean, self.std = ref.mean(0), ref.std(0).clamp(min=1e-6)
        self.reference = (ref - self.mean) / self.std
        return self

    @torch.no_grad()
    def score(self, features: Optional[SceneFeatures], batch: Batch,
              candidates: Optional[Candidates] = None) -> torch.Tensor:
        if self.reference is None:
            raise RuntimeError("EmbeddingKNN.score before fit")
        if features is None:
            raise ValueError("EmbeddingKNN needs the deep expert's SceneFeatures")
        x = ((features.center.detach().float().cpu() - self.mean) / self.std)
        k = min(self.k, self.reference.shape[0])
        out = [torch.cdist(x[i:i + self.chunk], self.reference).topk(k, dim=1, largest=False).values.mean(1)
               for i in range(0, x.shape[0], self.chunk)]
        return torch.cat(out).to(features.center.device) if out else x.new_zeros(0)


def history_kinematics(batch: Batch) -> torch.Tensor:
    """``[B, 5]`` of the centre agent's observed history (centre frame, metres, seconds):
    current speed (m/s), maximum speed, mean |Δspeed|/dt (m/s²), maximum |Δheading|/dt
    (rad/s, steps above 0.5 m/s only), path length (m). Invalid steps are excluded."""
    from apekit.data.layout import AgentColumns, dt_s

    d = batch["input_dict"]
    obj = d["obj_trajs"]
    cols = AgentColumns.of(obj)
    ar = torch.arange(obj.shape[0], device=obj.device)
    idx = d["track_index_to_predict"].long().to(obj.device)
    rows = obj[ar, idx]  # [B, T, 18 + T]
    valid = d["obj_trajs_mask"][ar, idx].bool()  # [B, T]
    dt = dt_s(batch).to(obj.device).float()[:, None]  # [B, 1]
    speed = rows[..., cols.velocity].norm(dim=-1) * valid  # [B, T]
    last = torch.where(valid, torch.arange(valid.shape[1], device=obj.device), -1).amax(dim=1).clamp(min=0)
    current = speed.gather(1, last[:, None])[:, 0]
    pair = valid[:, 1:] & valid[:, :-1]
    acc = (speed[:, 1:] - speed[:, :-1]).abs() / dt * pair
    mean_acc = acc.sum(1) / pair.sum(1).clamp(min=1)
    heading = torch.atan2(rows[..., cols.heading_sin], rows[..., cols.heading_cos])
    turn = torch.remainder(heading[:, 1:] - heading[:, :-1] + torch.pi, 2 * torch.pi) - torch.pi
    moving = pair & (speed[:, 1:] > 0.5) & (speed[:, :-1] > 0.5)
    yaw = (turn.abs() / dt * moving).amax(dim=1)
    step = (rows[:, 1:, cols.xy] - rows[:, :-1, cols.xy]).norm(dim=-1) * pair
    return torch.stack([current, speed.amax(dim=1), mean_acc, yaw, step.sum(1)], dim=1)


def _net_history(batch: Batch):
    """The centre agent's first, middle and last valid history positions (``[B, 2]`` each,
    centre frame, metres) and the time between the first and the last (``[B]``, seconds)."""
    from apekit.data.layout import AgentColumns, dt_s

    d = batch["input_dict"]
    obj = d["obj_trajs"]
    cols = AgentColumns.of(obj)
    B, T = obj.shape[0], obj.shape[2]
    ar = torch.arange(B, device=obj.device)
    idx = d["track_index_to_predict"].long().to(obj.device)
    xy = obj[ar, idx][..., cols.xy]  # [B, T, 2]
    valid = d["obj_trajs_mask"][ar, idx].bool()
    steps = torch.arange(T, device=obj.device)
    first = torch.where(valid, steps, T).amin(dim=1).clamp(max=T - 1)
    last = torch.where(valid, steps, -1).amax(dim=1).clamp(min=0)
    mid = torch.where(valid & (steps[None] <= (first + last)[:, None] // 2), steps, -1).amax(dim=1).clamp(min=0)
    elapsed = ((last - first).clamp(min=1) * dt_s(batch).to(obj.device)).float()
    return xy[ar, first], xy[ar, mid], xy[ar, last], elapsed


def net_velocity(batch: Batch) -> torch.Tensor:
    """``[B, 2]`` (m/s, centre frame): the centre agent's net history velocity, its displacement
    between its first and last valid history positions over the time between them (robust to
    position noise)."""
    p0, _, p1, elapsed = _net_history(batch)
    return (p1 - p0).float() / elapsed[:, None]


def net_kinematics(batch: Batch) -> torch.Tensor:
    """``[B, 2]`` of the centre agent's history, robust to position noise: net speed (m/s,
    displacement between its first and last valid history positions over the time between
    them) and net turn rate (rad/s, the angle between the first and the second half of that
    displacement, over the same time; 0 below 1 m of travel)."""
    p0, pm, p1, elapsed = _net_history(batch)
    net = (p1 - p0).norm(dim=-1)
    a, b = pm - p0, p1 - pm
    turn = torch.atan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], (a * b).sum(-1)).abs()
    turn = torch.where((a.norm(dim=-1) > 0.5) & (b.norm(dim=-1) > 0.5), turn, torch.zeros_like(turn))
    return torch.stack([net / elapsed, turn / elapsed], dim=1)


class KinematicRange(NoveltyScore):
    """``max_j`` over the ``features`` (default :func:`history_kinematics`; ``net``:
    :func:`net_kinematics`) of how far the sample lies outside the training ``[min, max]`` of
    feature j, in training standard deviations (0 inside)."""

    name = "kin"

    def __init__(self, features=history_kinematics, name: str = "kin") -> None:
        self.features = features
        self.name = name
        self.low: Optional[torch.Tensor] = None
        self.high: Optional[torch.Tensor] = None
        self.scale: Optional[torch.Tensor] = None

    @torch.no_grad()
    def fit(self, encoder, batches: Iterable[Batch]) -> "KinematicRange":
        ref = torch.cat([self.features(b).float().cpu() for b in batches])
        self.low, self.high = ref.amin(0), ref.amax(0)
        self.scale = ref.std(0).clamp(min=1e-3)
        return self

    @torch.no_grad()
    def score(self, features: Optional[SceneFeatures], batch: Batch,
              candidates: Optional[Candidates] = None) -> torch.Tensor:
        if self.low is None:
            raise RuntimeError("KinematicRange.score before fit")
        x = self.features(batch).float().cpu()
        outside = torch.maximum(x - self.high, self.low - x).clamp(min=0.0) / self.scale
        return outside.amax(dim=1)


class EnsembleDisagreement(NoveltyScore):
    """The bootstrapped-variance statistic (m²) of a fitted
    :class:`~apekit_plugins.bootstrap_router.BootstrapRouter`'s members."""

    name = "bs"

    def __init__(self, bootstrap_router) -> None:
        self.router = bootstrap_router

    def score(self, features: Optional[SceneFeatures], batch: Batch,
              candidates: Optional[Candidates] = None) -> torch.Tensor:
        return self.router.variance(batch).float()


class ForecastConsistency(NoveltyScore):
    """``max_h min_k |v_k(h) − v| / (|v| + 1 m/s)`` (dimensionless): ``v_k(h)`` is the mean
    velocity mode k of the deep expert's forecast implies over its first ``h`` seconds
    (displacement from the centre agent's current position, centre frame, over ``h``), for each
    ``h`` of ``horizons_s`` (capped at the forecast's horizon); ``v`` is the agent's net history
    velocity (:func:`net_velocity`, robust to position noise). With ``direction=False``
    (``cons``) only speeds are compared, ``| |v_k| − |v| |``; with ``direction=True``
    (``dcons``) the velocity vectors, so a mode at the observed speed but heading elsewhere
    does not count as continuing the motion (the vector gap is never below the speed gap).
    A model asked about motion it never saw (a highway for an urban model) forecasts motion it
    knows, not the one it is shown, so no mode continues the observed motion; in distribution
    some mode nearly always does. Needs no reference set: only the calibrated threshold."""

    name = "cons"
    reads_candidates = True

    def __init__(self, expert, horizons_s=(1.0,), name: Optional[str] = None, *, direction: bool = False) -> None:
        horizons = tuple(float(h) for h in (horizons_s if isinstance(horizons_s, (tuple, list)) else (horizons_s,)))
        if not horizons or not all(h > 0.0 for h in horizons):
            raise ValueError(f"horizons_s must be > 0 seconds, got {horizons_s!r}")
        self.expert = expert
        self.horizons_s = horizons
        self.direction = bool(direction)
        self.name = name or ("dcons" if self.direction else "cons")

    @torch.no_grad()
    def score(self, features: Optional[SceneFeatures], batch: Batch,
              candidates: Optional[Candidates] = None) -> torch.Tensor:
        from apekit.data.layout import dt_s

        name = getattr(self.expert, "name", None)
        if candidates is not None and name in candidates.names:
            # the forecast routing already made (modes padded by repeating the last one, which
            # leaves the minimum over modes unchanged): no second decode
            traj = candidates.trajectories[:, candidates.names.index(name)].detach().float()  # [B, K, F, 2]
        elif features is None:
            raise ValueError("ForecastConsistency needs the deep expert's SceneFeatures or its candidates")
        else:
            traj = self.expert.decode(features, batch).trajectories.detach().float()  # [B, K, F, 2]
        dt = dt_s(batch).to(traj.device).float()  # [B]
        ar = torch.arange(traj.shape[0], device=traj.device)
        velocity = net_velocity(batch).to(traj.device).float()  # [B, 2] m/s
        speed = velocity.norm(dim=-1)[:, None]  # [B, 1] m/s
        worst = torch.zeros(traj.shape[0], device=traj.device)
        for h in self.horizons_s:
            steps = torch.clamp(torch.round(h / dt).long(), 1, traj.shape[2])  # [B]
            implied = traj[ar, :, steps - 1] / (steps * dt)[:, None, None]  # [B, K, 2] m/s
            if self.direction:
                gap = (implied - velocity[:, None]).norm(dim=-1)  # [B, K]
            else:
                gap = (implied.norm(dim=-1) - speed).abs()
            worst = torch.maximum(worst, (gap / (speed + 1.0)).amin(dim=1))
        return worst.cpu()


class SupportAwareRouter(Router):
    """``inner``'s choice where every novelty score ≤ its calibrated threshold, else the rule
    expert (the last candidate: APE orders rule experts after deep ones).

    Args:
        inner: the router deciding inside the support (e.g. the learned router).
        novelty: a fitted :class:`NoveltyScore`, or several (outside the support when any
            exceeds its threshold).
        quantile: :meth:`calibrate` sets each threshold to this quantile of its scores on the
            source's validation split (so about ``1 − quantile`` of in-distribution samples
            fall back per score).
        per_sample: with False the rule expert is not lifted where a sample is outside: the
            choices are ``inner``'s and only ``outside_support`` is reported, for the set-level
            fallback to decide on (``learned+<novelty>@set-only``; :meth:`set_level_only`).
    """

    trainable = False

    def __init__(self, inner: Router, novelty, *, quantile: float = DEFAULT_SUPPORT_QUANTILE,
                 per_sample: bool = True) -> None:
        super().__init__()
        if not 0.0 <= float(quantile) <= 1.0:
            raise ValueError(f"quantile must be in [0, 1], got {quantile!r}")
        scores = list(novelty) if isinstance(novelty, (list, tuple)) else [novelty]
        if not scores:
            raise ValueError("SupportAwareRouter needs at least one novelty score")
        self.inner = inner
        self.novelties: List[NoveltyScore] = scores
        self.quantile = float(quantile)
        self.thresholds: Optional[List[float]] = None
        self.per_sample = bool(per_sample)
        joined = "+".join(n.name for n in scores)
        self.name = f"{inner.name}+{joined}" + ("" if self.per_sample else SET_ONLY_SUFFIX)
        self.config = {"quantile": self.quantile, "novelty": joined, "per_sample": self.per_sample}

    def set_level_only(self) -> "SupportAwareRouter":
        """The same calibrated support (thresholds shared, nothing refitted) with
        ``per_sample=False``: ``inner``'s choices, with the outside-the-support flags."""
        other = SupportAwareRouter(self.inner, self.novelties, quantile=self.quantile, per_sample=False)
        other.thresholds = None if self.thresholds is None else list(self.thresholds)
        return other

    @property
    def novelty(self) -> NoveltyScore:
        """The (first) novelty score."""
        return self.novelties[0]

    @property
    def threshold(self) -> Optional[float]:
        """The (first) calibrated threshold; None before :meth:`calibrate`."""
        return None if self.thresholds is None else self.thresholds[0]

    @torch.no_grad()
    def calibrate(self, propose, batches: Iterable[Batch]) -> "SupportAwareRouter":
        """Each threshold = ``quantile`` of its scores over ``batches`` (``propose(batch) ->
        features``, e.g. the primary deep expert's ``encode``)."""
        scores: List[List[torch.Tensor]] = [[] for _ in self.novelties]
        for b in batches:
            features = propose(b)
            for acc, novelty in zip(scores, self.novelties):
                acc.append(novelty.score(features, b).float().cpu())
        if not scores[0]:
            raise ValueError("SupportAwareRouter.calibrate got no samples")
        self.thresholds = [float(torch.quantile(torch.cat(acc).double(), self.quantile)) for acc in scores]
        return self

    def novel(self, features: Optional[SceneFeatures], batch: Batch,
              candidates: Optional[Candidates] = None) -> torch.Tensor:
        """``[B]`` bool: outside the calibrated support (any score above its threshold)."""
        if self.thresholds is None:
            raise RuntimeError(f"router {self.name!r} is not calibrated: call calibrate() first")
        flags = [(n.score(features, batch, candidates) if getattr(n, "reads_candidates", False)
                  else n.score(features, batch)).cpu() > t
                 for n, t in zip(self.novelties, self.thresholds)]
        return torch.stack(flags).any(dim=0)

    def score_and_novel(self, features: Optional[SceneFeatures], batch: Batch,
                        candidates: Candidates) -> Tuple[torch.Tensor, torch.Tensor]:
        """``([B, E] scores, [B] outside the support)``: the inner router's scores with the rule
        expert's lifted above every other where the sample is outside (unchanged with
        ``per_sample=False``)."""
        scores = self.inner.score(features, batch, candidates).clone()
        novel = self.novel(features, batch, candidates).to(scores.device)
        if not self.per_sample:
            return scores, novel
        lifted = scores.max(dim=1).values + 1.0
        scores[:, -1] = torch.where(novel, lifted, scores[:, -1])
        return scores, novel

    def score(self, features: Optional[SceneFeatures], batch: Batch, candidates: Candidates) -> torch.Tensor:
        return self.score_and_novel(features, batch, candidates)[0]

    def select(self, features: Optional[SceneFeatures], batch: Batch, candidates: Candidates) -> RoutingDecision:
        """The routed decision, with ``outside_support`` set (the novelty is scored once)."""
        scores, novel = self.score_and_novel(features, batch, candidates)
        return self.decide(scores, candidates, outside_support=novel)


def support_aware(ape, spec: str = "cons", *, train_batches, val_batches, bootstrap_router=None,
                  quantile: float = DEFAULT_SUPPORT_QUANTILE) -> SupportAwareRouter:
    """The calibrated support-aware router over ``ape.router`` (the default APE of ``apekit
    bench``, ``mix+cons@set-only``, reads the outside-the-support flags of ``support_aware(ape,
    "cons", ...)`` and falls back per set: :mod:`apekit.routing.output_mode`).

    Args:
        ape: a trained :class:`~apekit.routing.ensemble.APE` (its primary deep expert encodes).
        spec: novelty families, one name or several joined by ``+`` (:data:`NOVELTY_SCORES`).
        train_batches: the source's training batches (the reference set of ``knn``/``kin``/
            ``net``); a list, or a zero-argument callable returning a fresh iterable.
        val_batches: the source's validation batches (each threshold is ``quantile`` of its
            scores there); same forms.
        bootstrap_router: a fitted bootstrap router (needed by ``bs``).

    Use it as ``APE(ape.experts, support_aware(ape, ...))``.
    """
    deep = ape.primary
    if deep is None:
        raise ValueError("support-aware routing needs a deep expert in the ensemble (it encodes the scene)")
    fresh = lambda batches: batches() if callable(batches) else batches  # noqa: E731
    train = train_batches if callable(train_batches) else list(train_batches)
    novelties = make_novelties(spec, bootstrap_router, deep)
    with torch.no_grad():
        for novelty in novelties:
            novelty.fit(deep.encode, fresh(train))
        return SupportAwareRouter(ape.router, novelties, quantile=quantile).calibrate(deep.encode, fresh(val_batches))


#: The novelty families by name (``make_novelty``).
NOVELTY_SCORES = ("knn", "kin", "net", "bs", "cons", "dcons")


def make_novelties(spec: str, bootstrap_router=None, expert=None) -> List[NoveltyScore]:
    """The fresh scores of a support entry: one family name or several joined by ``+``
    (``"cons+bs"``)."""
    names = [n for n in str(spec).split("+")]
    if not names or any(not n for n in names):
        raise ValueError(f"bad support entry {spec!r}: family names joined by '+', known: {NOVELTY_SCORES}")
    return [make_novelty(n, bootstrap_router, expert) for n in names]


def needs_bootstrap(support: Iterable[str]) -> bool:
    """Whether any support entry uses the bootstrap members' disagreement (``bs``)."""
    from apekit.routing.set_fallback import split_support

    return any("bs" in split_support(entry)[0].split("+") for entry in support)


def make_novelty(name: str, bootstrap_router=None, expert=None) -> NoveltyScore:
    """A fresh :class:`NoveltyScore` by name; ``"bs"`` needs the fitted bootstrap router,
    ``"cons"``/``"dcons"`` the deep expert."""
    if name in ("cons", "dcons"):
        if expert is None:
            raise ValueError(f"novelty {name!r} needs the deep expert (its own forecast is scored)")
        return ForecastConsistency(expert, direction=name == "dcons")
    if name == "knn":
        return EmbeddingKNN()
    if name == "kin":
        return KinematicRange()
    if name == "net":
        return KinematicRange(net_kinematics, name="net")
    if name == "bs":
        if bootstrap_router is None:
            raise ValueError("novelty 'bs' needs a bootstrap router (its members' disagreement)")
        return EnsembleDisagreement(bootstrap_router)
    raise ValueError(f"unknown novelty score {name!r}; known: {NOVELTY_SCORES}")
