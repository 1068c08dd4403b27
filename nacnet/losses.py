"""NACNet losses (the paper, Sec. 3.1, Eq. 3-7).

``L = L_cls + a_mod L_mod + a_ns L_ns``, summed over the NAC blocks (``blocks="all"``: stage 1)
or taken on the last block only (``blocks="last"``: stage 2). The noise loss is always on the
last block and only when enabled (stage 2).

- :func:`classification_loss`: weighted binary cross-entropy on the *outlier* probability,
  per pair ``beta_out * mean_outliers(BCE) + beta_in * mean_inliers(BCE)``, averaged over pairs.
- :func:`model_loss`: symmetric epipolar distance of the predicted E on the 400 virtual
  correspondences of the ground truth (:func:`nacnet.geometry.virtual_points`), each clamped at
  ``clamp`` (0.1), averaged.
- :func:`noise_loss`: L2 distance between the denoised and the noise-free matches over the GT
  inliers, per view, averaged over the pair's inliers, the two views summed.
- :func:`outlier_mass_loss` (beyond the paper, weight ``weight_mass``, 0 = off): ``-log`` of the
  share of the weighted eight-point's confidence that lies on GT inliers. The weighted DLT is
  exact on noise-free inliers only when the outliers carry (almost) no weight; this term asks for
  that directly, with a gradient that does not vanish while E is still far off (where the
  clamped model loss saturates) and that concentrates on the outliers that carry weight.
  Measured (nacnet-cpu-v2 continued, 750 steps): it lowers the outlier mass but also concentrates
  the weight on few inliers (effective number of matches 260 -> 32), which costs more accuracy
  than it gains; see ``weight_prob_mass``.
- The same on the inlier probabilities (``weight_prob_mass``, beyond the paper, 0 = off):
  ``-log(sum_inliers Yhat / sum_all Yhat)``, the outlier share of the *inlier-probability* mass.
  ``Yhat <= 1`` per match, so it cannot be lowered by concentrating weight on a few inliers; it
  asks the classifier to leave the outliers with essentially no probability (the weighted DLT's
  need), where the BCE's gradient fades once an outlier's probability is merely small.
- :func:`inlier_spread_loss` (beyond the paper, weight ``weight_spread``, 0 = off):
  ``KL(u || C)``, with ``u`` uniform over the pair's GT inliers and ``C`` the confidence. Its
  minimum is the plain eight-point on exactly the GT inliers, which is far more accurate than
  the confidences the model and mass losses converge to (the measurements are in
  ``docs/training.md``, "Losses beyond the paper"). The gradient with
  respect to each match's score ``log Yhat + W`` is ``C - u`` (bounded), so the term pulls weight
  off the outliers *and* spreads it over the inliers.
- :func:`inlier_concentration_loss` (beyond the paper, weight ``weight_inlier_ess``, 0 = off):
  ``log(n_in / ESS)``, with ``ESS = 1 / sum_i p_i^2`` the effective number of GT inliers that
  carry the confidence *within the inliers* (``p = C`` restricted to the GT inliers,
  renormalized). 0 iff the inliers' share is uniform, ``log n_in`` when one inlier has it all.
  It does not depend on the outliers' confidences at all, so it spreads the weight over the
  inliers without the mode-covering pull of the KL term (which, to avoid a tiny ``C`` on any
  GT inlier, also raises the outliers that look like them); the outliers are left to
  ``weight_mass``. Use the two together.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from nacnet.geometry import symmetric_epipolar_distance, virtual_points

default_loss_conf: dict[str, Any] = {
    "beta_in": 1.0,  # weight of the inliers' mean BCE (paper: 1)
    "beta_out": 10.0,  # weight of the outliers' mean BCE (paper: 10)
    "weight_cls": 1.0,  # weight of the whole classification term
    "weight_model": 1.0,  # a_mod
    "weight_noise": 100.0,  # a_ns
    "weight_mass": 0.0,  # weight of outlier_mass_loss on the confidences (beyond the paper; 0 = off)
    "weight_prob_mass": 0.0,  # weight of outlier_mass_loss on the inlier probabilities (0 = off)
    "weight_spread": 0.0,  # weight of inlier_spread_loss, KL(uniform on GT inliers || C) (0 = off)
    "weight_inlier_ess": 0.0,  # weight of inlier_concentration_loss, log(n_in / ESS of C on the inliers)
    "model_clamp": 0.1,  # clamp of each virtual point's symmetric epipolar distance
    "blocks": "all",  # "all" (stage 1) or "last" (stage 2)
    "noise": False,  # add the noise loss on the last block (stage 2)
}


def _pair_mean(v: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of ``v (B, N)`` over ``m (B, N)`` per pair, and whether the pair had any element."""
    n = m.sum(-1)
    return (v * m).sum(-1) / n.clamp_min(1), n > 0


def classification_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    mask: torch.Tensor | None = None,
    beta_in: float = 1.0,
    beta_out: float = 10.0,
) -> torch.Tensor:
    """Weighted BCE on the outlier probability ``sigmoid(logits)``.

    Args:
        logits: ``(B, N)`` outlier logits; labels: ``(B, N)`` bool, True = GT inlier;
        mask: ``(B, N)`` bool real matches (padding excluded).
    Returns:
        ``(B,)`` per-pair loss ``beta_out * mean_outliers + beta_in * mean_inliers``.
    """
    labels = labels.bool()
    if mask is None:
        mask = torch.ones_like(labels)
    bce = F.binary_cross_entropy_with_logits(logits, (~labels).to(logits.dtype), reduction="none")
    m = mask.to(logits.dtype)
    l_in, _ = _pair_mean(bce, m * labels.to(logits.dtype))
    l_out, _ = _pair_mean(bce, m * (~labels).to(logits.dtype))
    return beta_out * l_out + beta_in * l_in


def model_loss(E: torch.Tensor, virtual: torch.Tensor, clamp: float = 0.1) -> torch.Tensor:
    """Clamped symmetric epipolar distance of ``E (B, 3, 3)`` on the virtual matches
    ``(B, K, 4)`` (normalized coordinates, exact on the GT E). Returns ``(B,)``."""
    d = symmetric_epipolar_distance(E, virtual.to(E.dtype))
    return d.clamp(max=clamp).mean(-1)


def noise_loss(
    x_denoised: torch.Tensor, x_clean: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Per view L2 distance of the denoised matches to the noise-free ones over the GT inliers.

    Args:
        x_denoised, x_clean: ``(B, N, 4)``; labels: ``(B, N)`` bool GT inliers; mask: padding.
    Returns:
        ``(B,)``: mean over inliers of ``|d0|`` plus mean over inliers of ``|d1|`` (0 for a pair
        without inliers).
    """
    m = labels.bool()
    if mask is not None:
        m = m & mask.bool()
    m = m.to(x_denoised.dtype)
    diff = x_denoised - x_clean.to(x_denoised.dtype)
    # the norm's gradient is NaN at 0; add a tiny epsilon inside the square root
    d0 = (diff[..., :2].square().sum(-1) + 1e-16).sqrt()
    d1 = (diff[..., 2:].square().sum(-1) + 1e-16).sqrt()
    l0, _ = _pair_mean(d0, m)
    l1, _ = _pair_mean(d1, m)
    return l0 + l1


def outlier_mass_loss(
    confidence: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor | None = None, eps: float = 1e-6
) -> torch.Tensor:
    """``-log(sum of the confidence over the GT inliers + eps)`` per pair.

    Args:
        confidence: ``(B, N)`` weights of the weighted eight-point (sum to 1 per pair);
        labels: ``(B, N)`` bool GT inliers; mask: ``(B, N)`` bool real matches.
    Returns:
        ``(B,)``; 0 for a pair without GT inliers (nothing to put the weight on).
    """
    m = labels.bool()
    if mask is not None:
        m = m & mask.bool()
    inlier_mass = (confidence * m.to(confidence.dtype)).sum(-1)
    loss = -torch.log(inlier_mass.clamp_min(0.0) + eps)
    return torch.where(m.any(-1), loss, torch.zeros_like(loss))


def _log_score(logits: torch.Tensor, weight_logits: torch.Tensor) -> torch.Tensor:
    """``log(Yhat exp(W))`` per match (float32): the confidence's softmax argument (paper Eq. 2)."""
    return F.logsigmoid(-logits.float()) + weight_logits.float()


def inlier_spread_loss(
    logits: torch.Tensor, weight_logits: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """``KL(u || C)`` per pair: ``u`` uniform over the GT inliers, ``C`` the confidence.

    ``C = softmax(log Yhat + W)`` over the pair's real matches (paper Eq. 2), computed here in log
    space so that the term stays finite and its gradient alive where ``C`` underflows:
    ``KL = -mean_{GT inliers} log C_i - log n_in`` (0 iff ``C = u``).

    Args:
        logits: ``(B, N)`` outlier logits (``Yhat = sigmoid(-logits)``); weight_logits: ``(B, N)``
        ``W``; labels: ``(B, N)`` bool GT inliers; mask: ``(B, N)`` bool real matches.
    Returns:
        ``(B,)`` in nats; 0 for a pair without GT inliers.
    """
    score = _log_score(logits, weight_logits)
    m = labels.bool()
    if mask is not None:
        score = score.masked_fill(~mask.bool(), float("-inf"))
        m = m & mask.bool()
    log_c = torch.log_softmax(score, dim=-1)
    n = m.sum(-1)
    mean_log_c = log_c.masked_fill(~m, 0.0).sum(-1) / n.clamp_min(1)
    loss = -mean_log_c - torch.log(n.clamp_min(1).to(log_c.dtype))
    return torch.where(n > 0, loss, torch.zeros_like(loss))


def inlier_concentration_loss(
    logits: torch.Tensor, weight_logits: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """``log(n_in * sum_i p_i^2)`` per pair, ``p`` the confidence restricted to the GT inliers.

    ``p_i = softmax_{GT inliers}(log Yhat + W)`` (the confidence ``C_i / sum_{inliers} C``), in
    log space: ``log n_in + logsumexp_i(2 log p_i)``. ``>= 0``; 0 iff ``p`` is uniform; independent
    of the outliers' scores.

    Args:
        logits: ``(B, N)`` outlier logits; weight_logits: ``(B, N)`` ``W``; labels: ``(B, N)`` bool
        GT inliers; mask: ``(B, N)`` bool real matches.
    Returns:
        ``(B,)`` in nats; 0 for a pair with fewer than 2 GT inliers.
    """
    m = labels.bool()
    if mask is not None:
        m = m & mask.bool()
    score = _log_score(logits, weight_logits).masked_fill(~m, float("-inf"))
    n = m.sum(-1)
    ok = n > 1
    score = torch.where(ok[:, None], score, torch.zeros_like(score))  # no all -inf rows (NaN)
    log_p = torch.log_softmax(score, dim=-1)
    log_sum_p2 = torch.logsumexp((2 * log_p).masked_fill(~m, float("-inf")), dim=-1)
    loss = torch.log(n.clamp_min(1).to(log_p.dtype)) + log_sum_p2
    return torch.where(ok, loss, torch.zeros_like(loss))


class NACNetLoss(nn.Module):
    """The training loss. ``NACNetLoss(**conf)`` (keys: :data:`default_loss_conf`).

    ``forward(pred, batch)`` takes the model output and a batch from
    :func:`nacnet.data.collate` (``labels``, ``mask``, ``x_clean``, ``E``, and ``virtual`` if
    precomputed) and returns a dict of scalars: ``total`` (to back-propagate), ``cls``,
    ``model``, ``noise`` (summed over the blocks used) and ``cls/<k>``, ``model/<k>`` per block.
    """

    def __init__(self, **conf: Any):
        super().__init__()
        unknown = set(conf) - set(default_loss_conf)
        if unknown:
            raise ValueError(f"NACNetLoss: unknown config keys {sorted(unknown)}; known: {sorted(default_loss_conf)}")
        self.conf = {**default_loss_conf, **conf}
        if self.conf["blocks"] not in ("all", "last"):
            raise ValueError(f"NACNetLoss: blocks must be 'all' or 'last', got {self.conf['blocks']!r}")

    def forward(self, pred: dict[str, Any], batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        c = self.conf
        labels, mask = batch["labels"], batch.get("mask")
        virtual = batch.get("virtual")
        if virtual is None:
            virtual = virtual_points(batch["E"].double())
        blocks = pred["blocks"] if c["blocks"] == "all" else pred["blocks"][-1:]
        out: dict[str, torch.Tensor] = {}
        cls_sum = 0.0
        mod_sum = 0.0
        mass_sum = 0.0
        first = len(pred["blocks"]) - len(blocks)
        for k, b in enumerate(blocks, start=first):
            l_cls = classification_loss(b["logits"], labels, mask, c["beta_in"], c["beta_out"]).mean()
            l_mod = model_loss(b["E"], virtual, c["model_clamp"]).mean()
            if c["weight_mass"]:
                l_mass = outlier_mass_loss(b["confidence"], labels, mask).mean()
                mass_sum = mass_sum + c["weight_mass"] * l_mass
                out[f"mass/{k}"] = l_mass.detach()
            if c["weight_prob_mass"]:
                y = torch.sigmoid(-b["logits"])
                if mask is not None:
                    y = y * mask.to(y.dtype)
                l_pm = outlier_mass_loss(y / y.sum(-1, keepdim=True).clamp_min(1e-12), labels, mask).mean()
                mass_sum = mass_sum + c["weight_prob_mass"] * l_pm
                out[f"prob_mass/{k}"] = l_pm.detach()
            if c["weight_spread"]:
                l_sp = inlier_spread_loss(b["logits"], b["weight_logits"], labels, mask).mean()
                mass_sum = mass_sum + c["weight_spread"] * l_sp
                out[f"spread/{k}"] = l_sp.detach()
            if c["weight_inlier_ess"]:
                l_ess = inlier_concentration_loss(b["logits"], b["weight_logits"], labels, mask).mean()
                mass_sum = mass_sum + c["weight_inlier_ess"] * l_ess
                out[f"inlier_ess/{k}"] = l_ess.detach()
            out[f"cls/{k}"] = l_cls.detach()
            out[f"model/{k}"] = l_mod.detach()
            cls_sum = cls_sum + l_cls
            mod_sum = mod_sum + l_mod
        total = c["weight_cls"] * cls_sum + c["weight_model"] * mod_sum
        if c["weight_mass"] or c["weight_prob_mass"] or c["weight_spread"] or c["weight_inlier_ess"]:
            total = total + mass_sum
        if c["noise"]:
            l_ns = noise_loss(pred["blocks"][-1]["x_denoised"], batch["x_clean"], labels, mask).mean()
            total = total + c["weight_noise"] * l_ns
        else:
            l_ns = torch.zeros((), dtype=total.dtype, device=total.device)
        out.update(total=total, cls=cls_sum.detach(), model=mod_sum.detach(), noise=l_ns.detach())
        return out
