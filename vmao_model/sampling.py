"""Contact tuples from a trained model, restricted to the expert-defined affordance region.

The planner asks for K candidate grasps and tries them in turn (paper section 3.3: "the
framework will iteratively sample contact point distributions ... multiple times").

- :class:`~vmao_model.cvae.ContactCVAE`: K latent codes ``z ~ N(0, I)``, one decoded map each;
  per map and finger, the most probable point inside the affordance region. Rows can repeat
  when two codes decode to the same argmax, and the two fingers of a row are chosen
  independently, as in the paper — unless ``width`` is given (both models): then each row is
  the most probable pair of *different* points whose distance the gripper can close on (among
  the ``WIDTH_CANDIDATES`` most probable points of each finger). A map whose two fingers peak
  on the same point (an undertrained model's usual output) otherwise gives a zero-width grasp
  that no planner can realise. With ``width``, rows are also kept ``DRAW_SEPARATION`` apart
  (:func:`distinct_draws`): a code whose best pair an earlier code took takes its next best.
  Top-1's K rows are picked so from its ``DRAW_POOL`` x K best pairs.
- :class:`~vmao_model.cvae.Top1Baseline`: one deterministic map. Returning K copies of its
  argmax would give a planner nothing to retry with, so it returns the K best *distinct*
  pairs ``(i, j)``, ``i != j``, ranked by ``log p1(i) + log p2(j)`` (independent fingers). Row 0
  is the paper's Top-1 grasp (unless both fingers' argmax fall on the same point, which
  no gripper can realise); with ``width``, the K best pairs the gripper can close on come first.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .cvae import ContactCVAE, Level, Top1Baseline

WIDTH_CANDIDATES = 64  # most probable points per finger among which a pair of feasible width is sought
# cos 25 deg: the least a finger's contact normal faces the closing axis for an antipodal pair (inside
# the friction cone of 0.65, 33 deg). The evaluation's normals are the registered part models'
# (scan.model_normals), exact on their faces. Quickstart checkpoint, pliers_b, Sawyer, sequential,
# estimated, 16 runs: 45 deg 3, 25 deg 10, 15 deg 10, 10 deg 8 successes.
ANTIPODAL_COS = 0.906
# m: how far apart (pair midpoints) the CVAE's K draws are kept. A collapsed posterior decodes every
# code to one map, and K copies of its best pair give a planner that refused it nothing to retry with
# (laptop_c, sequential, 50 runs: 15 ended no_path after 5 identical attempts).
DRAW_SEPARATION = 0.01
MAX_PAIR_OFFSET = 0.015  # m: a pair's points may lie this far apart across its closing axis (~ a scan spacing)
DRAW_POOL = 4  # x K: the best pairs per map among which distinct_draws looks for separated ones


def _check(xyz: torch.Tensor, rgb: torch.Tensor, mask: torch.Tensor, k: int) -> None:
    if xyz.dim() != 2 or xyz.shape[1] != 3:
        raise ValueError(f"sample_contact_tuples: xyz must be [N, 3], got {tuple(xyz.shape)}")
    N = xyz.shape[0]
    if rgb.dim() != 2 or rgb.shape[0] != N:
        raise ValueError(f"sample_contact_tuples: rgb must be [N={N}, C], got {tuple(rgb.shape)}")
    if mask.shape != (N,) or mask.dtype != torch.bool:
        raise ValueError(f"sample_contact_tuples: affordance_mask must be a bool tensor of shape "
                         f"[{N}], got {mask.dtype} {tuple(mask.shape)}")
    if not bool(mask.any()):
        raise ValueError("sample_contact_tuples: affordance_mask is empty; no point may be grasped")
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"sample_contact_tuples: k must be a positive int, got {k!r}")


def best_distinct_pairs(logits: torch.Tensor, mask: torch.Tensor, k: int) -> torch.Tensor:
    """The ``k`` best pairs of distinct points: ``logits [N, 2]``, ``mask [N]`` -> ``[k, 2]``.

    Exact without scoring all N^2 pairs: a pair among the k best with ``i != j`` must have
    ``i`` among finger 1's k+1 best points (else k+1 better ``i'`` paired with the same ``j``
    give at least k better valid pairs), and likewise for ``j``.
    """
    m = int(mask.sum())
    if m * (m - 1) < k:
        raise ValueError(f"best_distinct_pairs: the affordance region has {m} points, "
                         f"fewer than the {k} distinct finger pairs asked for")
    score = F.logsigmoid(logits.float()).masked_fill(~mask.unsqueeze(-1), float("-inf"))
    c = min(k + 1, m)
    v1, i1 = score[:, 0].topk(c)
    v2, i2 = score[:, 1].topk(c)
    pair = (v1.unsqueeze(1) + v2.unsqueeze(0)).masked_fill(i1.unsqueeze(1) == i2.unsqueeze(0), float("-inf"))
    flat = pair.flatten().topk(k).indices
    return torch.stack([i1[flat // c], i2[flat % c]], dim=-1)


def best_pairs_within(logits: torch.Tensor, xyz: torch.Tensor, width: tuple[float, float], k: int = 1,
                      candidates: int = WIDTH_CANDIDATES, max_rise: float | None = None,
                      normals: torch.Tensor | None = None, min_facing: float = ANTIPODAL_COS,
                      with_feasible: bool = False, max_offset: float = MAX_PAIR_OFFSET, widen: bool = True):
    """Per map, the ``k`` most probable pairs of distinct points a gripper can close on:
    ``logits [B, N, 2]`` (masked points at -inf), ``xyz [N, 3]`` -> ``[B, k, 2]``. Pairs are sought
    among each finger's ``candidates`` most probable points, and once among 4 times as many where a
    map has none there; where fewer than ``k`` such pairs exist, the rest are the best pairs
    regardless (the planner then refuses them, as it would have). ``with_feasible``: also return
    which of the pairs ([B, k] bool) are feasible.

    Without ``normals``, the closing axis is the line through the two points: feasible when their
    distance lies within ``width`` (m) and, with ``max_rise``, the axis rises at most that sine out
    of the horizontal (z up): a part lying flat on the table, such as a plier half, cannot be
    pinched top to bottom, one finger under the table.

    With ``normals [N, 3]`` (outward, unit) the pair is antipodal and closes along its faces'
    normals, as the evaluation turns it (the axis ``n1 - n2``, normalised): each normal within
    ``min_facing`` (cosine) of it, the points' separation along it within ``width``, their offset
    across it at most ``max_offset`` (m; the turn moves the fingers by half of it each), and
    ``max_rise`` on that axis. A 10 mm laptop lid holds no two points of a 2048-point scan 13 mm
    apart or closer (laptop_c, a hanging lid: 251 points in its region, no pair): pinches across it
    are only found along the normals."""
    lo, hi = width
    c = min(max(candidates, k + 1), logits.shape[1])
    wider = min(4 * c, logits.shape[1]) if widen else c
    score = F.logsigmoid(logits.float())
    v1, i1 = score[..., 0].topk(c, dim=1)  # [B, c]
    v2, i2 = score[..., 1].topk(c, dim=1)
    diff = xyz[i1].unsqueeze(2) - xyz[i2].unsqueeze(1)  # [B, c, c, 3]
    distinct = i1.unsqueeze(2) != i2.unsqueeze(1)
    if normals is None:  # the closing axis: the line through the points
        dist = diff.norm(dim=-1)  # [B, c, c]
        ok = distinct & (dist >= lo) & (dist <= hi)
        if max_rise is not None:
            ok &= diff[..., 2].abs() <= max_rise * dist
    else:  # the closing axis: along the faces' normals, as the pair is turned to close (module docstring)
        n1, n2 = normals[i1].unsqueeze(2), normals[i2].unsqueeze(1)  # [B, c, 1, 3], [B, 1, c, 3]
        axis = n1 - n2  # finger 1's face looks along +axis, away from finger 2
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        along = (diff * axis).sum(-1)  # [B, c, c]: the width the gripper closes to
        side = (diff - along.unsqueeze(-1) * axis).norm(dim=-1)  # how far the turn moves the fingers, together
        ok = (distinct & (along >= lo) & (along <= hi) & (side <= max_offset)
              & ((n1 * axis).sum(-1) >= min_facing) & (-(n2 * axis).sum(-1) >= min_facing))
        if max_rise is not None:
            ok &= axis[..., 2].abs() <= max_rise
    total = v1.unsqueeze(2) + v2.unsqueeze(1)
    # Feasible pairs first, then the others, each group by probability: feasible scores shifted to
    # >= 0, the others to <= -1 (exact whatever the logits' range); a point with itself or a masked
    # point never.
    valid = distinct & torch.isfinite(total)
    lowest = total.masked_fill(~valid, float("inf")).flatten(1).min(dim=1).values.view(-1, 1, 1)
    highest = total.masked_fill(~valid, float("-inf")).flatten(1).max(dim=1).values.view(-1, 1, 1)
    rank = torch.where(ok, total - lowest, total - highest - 1.0).masked_fill(~valid, float("-inf"))
    top = rank.flatten(1).topk(k, dim=1)  # [B, k]
    if not bool(torch.isfinite(top.values).all()):
        raise ValueError(f"best_pairs_within: fewer than {k} distinct finger pairs inside the affordance region")
    flat = top.indices
    feasible = ok.flatten(1).gather(1, flat)
    if wider > c and not bool(feasible[:, 0].all()):  # a map with no feasible pair among its best points:
        return best_pairs_within(logits, xyz, width, k, wider, max_rise, normals, min_facing,  # look further
                                 with_feasible, max_offset, widen=False)
    pairs = torch.stack([i1.gather(1, flat // c), i2.gather(1, flat % c)], dim=-1)
    return (pairs, feasible) if with_feasible else pairs


@torch.no_grad()
def sample_contact_tuples(
    model: ContactCVAE | Top1Baseline,
    xyz: torch.Tensor,
    rgb: torch.Tensor,
    affordance_mask: torch.Tensor,
    k: int,
    generator: torch.Generator | None = None,
    decode_batch: int = 8,
    width: tuple[float, float] | None = None,
    max_rise: float | None = None,
    normals: torch.Tensor | None = None,
    min_facing: float = ANTIPODAL_COS,
    separation: float = DRAW_SEPARATION,
    code_pool: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """K contact tuples for one scene.

    ``xyz [N, 3]``, ``rgb [N, 3]``, ``affordance_mask [N]`` (bool) -> ``indices [K, 2]`` (long,
    into the scan) and ``points [K, 2, 3]`` (``xyz[indices]``), on ``xyz``'s device. Every
    index lies inside the mask. The model runs in eval mode (restored afterwards); the CVAE
    encodes the scene once and decodes ``decode_batch`` latent codes at a time. ``generator``
    draws the CVAE's codes (unused for Top-1). ``width`` (min, max) m: each row is the most
    probable pair the gripper can close on (:func:`best_pairs_within`; Top-1: its k best);
    None: the two fingers' argmax (CVAE), the k best distinct pairs (Top-1). ``max_rise`` (with
    ``width``): the closing axis's largest sine above the horizontal (:func:`best_pairs_within`).
    ``normals [N, 3]`` (with ``width``): outward surface normals; feasible pairs are antipodal.
    With ``width``, the CVAE's rows are also set apart (:func:`distinct_draws`, ``separation`` m).
    ``code_pool`` (CVAE): draw ``code_pool * k`` codes and keep the ``k`` whose maps put the most
    probability inside the mask (both fingers), in draw order -- sampling conditioned on the part:
    where the codes separate the modes (one handle or the other) a code of the other part's mode
    would otherwise be spent on its map's faint tail inside this one. 1: every code drawn is kept.
    """
    if isinstance(code_pool, bool) or not isinstance(code_pool, int) or code_pool < 1:
        raise ValueError(f"sample_contact_tuples: code_pool must be a positive int, got {code_pool!r}")
    if not isinstance(model, (ContactCVAE, Top1Baseline)):
        raise TypeError(f"sample_contact_tuples: expected ContactCVAE or Top1Baseline, got {type(model).__name__}")
    xyz, rgb, mask = torch.as_tensor(xyz), torch.as_tensor(rgb), torch.as_tensor(affordance_mask)
    _check(xyz, rgb, mask, k)
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    try:
        xyz_b = xyz.to(device, torch.float32).unsqueeze(0)
        rgb_b = rgb.to(device, torch.float32).unsqueeze(0)
        model.check_inputs(xyz_b, rgb_b, None)
        mask_d = mask.to(device)
        nrm = None if normals is None else torch.as_tensor(normals).to(device, torch.float32)
        geometry = model.geometry(xyz_b)  # once per scene, for every code
        m = int(mask.sum())
        pool = max(1, min(DRAW_POOL * k, m * (m - 1)))  # pairs per map that distinct_draws picks from
        levels = model.encode(xyz_b, rgb_b, geometry)
        if isinstance(model, Top1Baseline):
            logits = model.decoder(levels, None, geometry.up)[0]
            if width is None:
                indices = best_distinct_pairs(logits, mask_d, k)
            else:
                logits = logits.masked_fill(~mask_d.view(-1, 1), float("-inf"))
                ranked, ok = best_pairs_within(logits[None], xyz_b[0], width, pool, max_rise=max_rise,
                                               normals=nrm, min_facing=min_facing, with_feasible=True)  # [1, pool, 2]
                indices = distinct_draws(ranked.expand(k, -1, -1), ok.expand(k, -1), xyz_b[0], separation)
        else:
            z = model.sample_z(k * code_pool, generator)
            chunks, inside = [], []
            for zc in z.split(decode_batch):
                b = zc.shape[0]
                levels_b = [Level(l.xyz.expand(b, -1, -1), l.features.expand(b, -1, -1)) for l in levels]
                logits = model.decoder(levels_b, zc, geometry.expand(b).up)
                inside.append((torch.sigmoid(logits) * mask_d.view(1, -1, 1)).sum((1, 2)))  # [b]
                logits = logits.masked_fill(~mask_d.view(1, -1, 1), float("-inf"))
                if width is None:
                    chunks.append(logits.argmax(dim=1)[:, None])  # [b, 1, 2]
                else:
                    chunks.append(best_pairs_within(logits, xyz_b[0], width, pool, max_rise=max_rise, normals=nrm,
                                                    min_facing=min_facing, with_feasible=True))  # [b, pool, 2], [b, pool]
            # the k codes with the most mass inside the mask, in draw order (stable: ties keep the first)
            order = torch.sort(torch.cat(inside), descending=True, stable=True).indices[:k]
            keep = torch.sort(order).values
            if width is None:
                indices = torch.cat(chunks)[keep, 0]
            else:  # [k, pool, 2]: per code, its best pairs
                ranked, ok = torch.cat([c[0] for c in chunks])[keep], torch.cat([c[1] for c in chunks])[keep]
                indices = distinct_draws(ranked, ok, xyz_b[0], separation)
    finally:
        model.train(was_training)
    indices = indices.to(xyz.device)
    return indices, xyz[indices]


def distinct_draws(ranked: torch.Tensor, feasible: torch.Tensor, xyz: torch.Tensor, separation: float) -> torch.Tensor:
    """One pair per code, kept apart: ``ranked [K, m, 2]`` (per code, its pairs best first; feasible
    ones first, :func:`best_pairs_within`), ``feasible [K, m]`` (bool), ``xyz [N, 3]`` -> ``[K, 2]``.
    Code k takes its best feasible pair whose midpoint lies at least ``separation`` (m) from the
    midpoints of the pairs codes 0..k-1 took; its best pair when no feasible pair is that far. Code
    0 keeps its best pair; codes whose maps differ keep theirs too, unless they land on an earlier
    code's contacts."""
    mids = (xyz[ranked[..., 0]] + xyz[ranked[..., 1]]) / 2  # [K, m, 3]
    taken: list[torch.Tensor] = []
    rows = []
    for k in range(ranked.shape[0]):
        j = 0
        if taken:
            far = feasible[k] & (torch.cdist(mids[k], torch.stack(taken)) >= separation).all(dim=1)  # [m]
            j = int(far.nonzero()[0]) if bool(far.any()) else 0
        rows.append(ranked[k, j])
        taken.append(mids[k, j])
    return torch.stack(rows)


def argmax_spread(probs: torch.Tensor, xyz: torch.Tensor) -> float:
    """How far apart the maps of several latent codes put their contacts: ``probs [K, N, 2]`` (one
    map per code), ``xyz [N, 3]`` -> the mean distance (m) between two codes' most probable points,
    over code pairs and both fingers. 0 when every code decodes to the same argmax (a collapsed
    posterior: the latent is ignored); where the data has several modes (a plier handle grasped
    near its tip or near the pivot) the codes should reach more than one of them."""
    if probs.dim() != 3 or probs.shape[1] != xyz.shape[0] or probs.shape[0] < 2:
        raise ValueError(f"argmax_spread: probs must be [K >= 2, N={xyz.shape[0]}, C], got {tuple(probs.shape)}")
    K = probs.shape[0]
    pts = xyz[probs.argmax(dim=1)]  # [K, C, 3]
    d = (pts.unsqueeze(0) - pts.unsqueeze(1)).norm(dim=-1)  # [K, K, C]
    return float(d.sum() / (K * (K - 1) * probs.shape[2]))
