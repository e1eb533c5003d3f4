"""Contact tuples inside the affordance region."""

import itertools
import math

import pytest
import torch

from vmao_model import ContactCVAE, Top1Baseline, best_distinct_pairs, sample_contact_tuples


@pytest.fixture
def scene(scenes):
    return scenes.xyz[0], scenes.rgb[0], scenes.box[0]


def test_cvae_samples_lie_inside_the_mask(tiny_config, scene):
    xyz, rgb, mask = scene
    torch.manual_seed(0)
    model = ContactCVAE(tiny_config).train()
    idx, pts = sample_contact_tuples(model, xyz, rgb, mask, k=20, generator=torch.Generator().manual_seed(1),
                                     decode_batch=6)
    assert idx.shape == (20, 2) and idx.dtype == torch.long and pts.shape == (20, 2, 3)
    assert mask[idx].all()
    assert torch.equal(pts, xyz[idx])
    assert model.training  # mode restored
    again, _ = sample_contact_tuples(model, xyz, rgb, mask, k=20, generator=torch.Generator().manual_seed(1))
    assert torch.equal(idx, again)  # the decode batch does not change the result


def test_cvae_picks_the_masked_argmax_of_each_decoded_map(tiny_config, scene):
    xyz, rgb, mask = scene
    torch.manual_seed(0)
    model = ContactCVAE(tiny_config)
    idx, _ = sample_contact_tuples(model, xyz, rgb, mask, k=3, generator=torch.Generator().manual_seed(5))
    z = model.sample_z(3, torch.Generator().manual_seed(5))
    model.eval()
    with torch.no_grad():
        logits = model(xyz.expand(3, -1, -1), rgb.expand(3, -1, -1), z=z).logits
    logits[:, ~mask] = float("-inf")
    assert torch.equal(idx, logits.argmax(1))


def test_top1_returns_the_best_distinct_pairs(tiny_config, scene):
    xyz, rgb, mask = scene
    torch.manual_seed(0)
    model = Top1Baseline(tiny_config)
    idx, pts = sample_contact_tuples(model, xyz, rgb, mask, k=5)
    assert idx.shape == (5, 2) and mask[idx].all() and (idx[:, 0] != idx[:, 1]).all()
    assert len({tuple(r) for r in idx.tolist()}) == 5
    model.eval()
    with torch.no_grad():
        score = torch.nn.functional.logsigmoid(model(xyz[None], rgb[None]).logits[0])
    inside = torch.nonzero(mask).flatten().tolist()
    ranked = sorted(((score[i, 0] + score[j, 1]).item(), i, j) for i, j in itertools.permutations(inside, 2))[::-1]
    assert [tuple(r) for r in idx.tolist()] == [(i, j) for _, i, j in ranked[:5]]


def test_best_distinct_pairs_brute_force():
    torch.manual_seed(0)
    logits = torch.randn(12, 2)
    logits[3] = 5.0  # the same point is best for both fingers: must not be paired with itself
    mask = torch.ones(12, dtype=torch.bool)
    mask[[0, 7]] = False
    pairs = best_distinct_pairs(logits, mask, k=10)
    score = torch.nn.functional.logsigmoid(logits)
    allowed = [(i, j) for i, j in itertools.permutations(range(12), 2) if mask[i] and mask[j]]
    ref = sorted(allowed, key=lambda p: -(score[p[0], 0] + score[p[1], 1]).item())[:10]
    assert [tuple(p) for p in pairs.tolist()] == ref
    with pytest.raises(ValueError, match="distinct finger pairs"):
        best_distinct_pairs(logits, torch.eye(12, dtype=torch.bool)[0], k=1)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda x, r, m, k: (x, r, torch.zeros_like(m), k), "empty"),
        (lambda x, r, m, k: (x, r, m[:-1], k), "affordance_mask"),
        (lambda x, r, m, k: (x, r, m.float(), k), "bool"),
        (lambda x, r, m, k: (x, r[:-1], m, k), "rgb"),
        (lambda x, r, m, k: (x[None], r, m, k), "xyz"),
        (lambda x, r, m, k: (x, r, m, 0), "positive int"),
        (lambda x, r, m, k: (x, r, m, 2.0), "positive int"),
    ],
)
def test_bad_input(tiny_config, scene, mutate, match):
    model = ContactCVAE(tiny_config)
    xyz, rgb, mask, k = mutate(*scene, 4)
    with pytest.raises(ValueError, match=match):
        sample_contact_tuples(model, xyz, rgb, mask, k)


def test_wrong_model_type(scene):
    with pytest.raises(TypeError, match="ContactCVAE or Top1Baseline"):
        sample_contact_tuples(torch.nn.Linear(3, 2), *scene, k=1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_model_with_cpu_inputs(tiny_config, scene):
    xyz, rgb, mask = scene
    model = ContactCVAE(tiny_config).cuda()
    idx, pts = sample_contact_tuples(model, xyz, rgb, mask, k=4, generator=torch.Generator().manual_seed(0))
    assert idx.device.type == "cpu" and mask[idx].all() and torch.equal(pts, xyz[idx])


def test_best_pairs_within_brute_force():
    """Feasible widths first, by probability; then the rest; never a point with itself."""
    from vmao_model.sampling import best_pairs_within

    torch.manual_seed(0)
    xyz = torch.rand(12, 3) * 0.1
    logits = torch.randn(1, 12, 2)
    logits[0, 3] = 5.0  # both fingers' argmax on one point: a zero-width grasp without the width rule
    logits[0, [0, 7]] = float("-inf")  # outside the mask
    width = (0.02, 0.06)
    pairs = best_pairs_within(logits, xyz, width, k=6, candidates=12)[0]
    score = torch.nn.functional.logsigmoid(logits[0])
    allowed = [(i, j) for i, j in itertools.permutations(range(12), 2) if i not in (0, 7) and j not in (0, 7)]

    def key(p):
        d = (xyz[p[0]] - xyz[p[1]]).norm().item()
        return (not (width[0] <= d <= width[1]), -(score[p[0], 0] + score[p[1], 1]).item())

    assert [tuple(p) for p in pairs.tolist()] == sorted(allowed, key=key)[:6]
    with pytest.raises(ValueError, match="distinct finger pairs"):
        best_pairs_within(logits[:, :2], xyz[:2], width, k=3)


def test_cvae_and_top1_with_a_width_close_on_feasible_pairs(tiny_config, scene):
    xyz, rgb, mask = scene
    torch.manual_seed(0)
    width = (0.01, 0.05)
    for model in (ContactCVAE(tiny_config), Top1Baseline(tiny_config)):
        idx, pts = sample_contact_tuples(model, xyz, rgb, mask, k=6, generator=torch.Generator().manual_seed(2),
                                         width=width)
        d = (pts[:, 0] - pts[:, 1]).norm(dim=-1)
        assert mask[idx].all() and (idx[:, 0] != idx[:, 1]).all()
        assert ((d >= width[0]) & (d <= width[1])).all(), d


def test_best_pairs_within_keeps_feasible_pairs_first_at_any_logit_scale():
    from vmao_model.sampling import best_pairs_within

    xyz = torch.tensor([[0.0, 0, 0], [0.001, 0, 0], [0.021, 0, 0]])  # only (0, 2) and (2, 0) are 2.05-6 cm apart
    logits = torch.tensor([[[1e5, 1e5], [0.0, 9e4], [-5e4, -1e5]]])  # and they score far below the others
    pairs = best_pairs_within(logits, xyz, (0.0205, 0.06), k=3, candidates=3)[0].tolist()
    assert pairs == [[2, 0], [0, 2], [0, 1]]  # the feasible ones by probability, then the best other pair


def test_best_pairs_within_a_rise_limit_keeps_closing_axes_near_horizontal():
    """With ``max_rise``, a pair pinching top to bottom (a plier half flat on the table) is not feasible."""
    from vmao_model.sampling import best_pairs_within

    xyz = torch.tensor([[0.0, 0, 0], [0.0, 0, 0.015], [0.02, 0, 0.0]])
    logits = torch.tensor([[[5.0, 0.0], [0.0, 5.0], [-3.0, -3.0]]])  # the vertical pair (0, 1) scores best
    assert best_pairs_within(logits, xyz, (0.01, 0.06), k=1)[0].tolist() == [[0, 1]]
    # (0, 2) is level; (0, 1) rises 1.0 (sine), (2, 1) 0.6: above 0.5
    assert best_pairs_within(logits, xyz, (0.01, 0.06), k=1, max_rise=0.5)[0].tolist() == [[0, 2]]


def test_best_pairs_within_with_normals_keeps_antipodal_pairs_only():
    """Four points of a 2 cm wide bar: two on its top face, one on each side. Without normals the
    most probable pair of the right width is the two top points (a pinch that meets nothing);
    with the outward normals it is the two sides."""
    from vmao_model.sampling import best_pairs_within

    xyz = torch.tensor([[0.0, -0.01, 0.01], [0.0, 0.01, 0.01], [0.0, -0.01, 0.0], [0.0, 0.01, 0.0]])
    xyz[1, 1] = 0.011  # top points 2.1 cm apart, sides 2 cm
    normals = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    logits = torch.tensor([[[4.0, 0.0], [0.0, 4.0], [1.0, 0.0], [0.0, 1.0]]])
    width = (0.015, 0.025)
    assert best_pairs_within(logits, xyz, width, k=1)[0].tolist() == [[0, 1]]
    assert best_pairs_within(logits, xyz, width, k=1, normals=normals)[0].tolist() == [[2, 3]]
    # finger 1 on the +y side and finger 2 on the -y side: the normals face the wrong way
    swapped = torch.tensor([[[4.0, 0.0], [0.0, 4.0], [0.0, 1.0], [1.0, 0.0]]])
    assert best_pairs_within(swapped, xyz, width, k=1, normals=normals)[0].tolist() == [[3, 2]]


def test_a_pair_closes_along_its_normals_within_the_offset_and_facing_limits():
    """Two points on opposite sides of a 1.4 cm handle, 1.3 cm apart along it too: feasible — the
    evaluation turns it to close along the side normals, 1.4 cm wide — but not 2 cm apart along it
    or more (beyond MAX_PAIR_OFFSET), nor with normals 30 degrees off their closing axis (ANTIPODAL_COS: 25)."""
    from vmao_model.sampling import ANTIPODAL_COS, MAX_PAIR_OFFSET, best_pairs_within

    assert abs(ANTIPODAL_COS - math.cos(math.radians(25))) < 1e-3 and MAX_PAIR_OFFSET == 0.015
    xyz = torch.tensor([[-0.007, 0.0, 0.0], [0.007, 0.013, 0.0], [-0.007, 0.03, 0.0], [0.007, 0.03, 0.0]])
    normals = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    logits = torch.tensor([[[4.0, 0.0], [0.0, 4.0], [1.0, 0.0], [0.0, 1.0]]])
    width = (0.01, 0.025)
    assert best_pairs_within(logits, xyz, width, k=1, normals=normals)[0].tolist() == [[0, 1]]
    far = xyz.clone()
    far[1, 1] = 0.05  # 5 cm along the handle from point 0, 2 cm from point 2: the straight pair is taken
    assert best_pairs_within(logits, far, width, k=1, normals=normals)[0].tolist() == [[2, 3]]
    tilted = normals.clone()
    tilted[0] = torch.tensor([-math.cos(math.radians(60)), -math.sin(math.radians(60)), 0.0])  # 60 deg off
    tilted[1] = torch.tensor([math.cos(math.radians(0)), 0.0, 0.0])  # the axis: 30 deg off each
    assert best_pairs_within(logits, xyz, width, k=1, normals=tilted)[0].tolist() == [[2, 3]]
    # a 1 cm plate whose two faces' points lie 1 cm apart sideways (a 2048-point scan's spacing): 1.4 cm
    # between them, beyond a lid's width range, yet 1 cm along the normals — a pinch straight across
    plate = torch.tensor([[0.0, 0.0, 0.01], [0.01, 0.0, 0.0]])
    up = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    pairs, ok = best_pairs_within(torch.tensor([[[1.0, 0.0], [0.0, 1.0]]]), plate, (0.008, 0.012), k=1,
                                  normals=up, with_feasible=True)
    assert pairs[0].tolist() == [[0, 1]] and bool(ok[0, 0])


def test_argmax_spread_is_zero_for_one_mode_and_the_mode_distance_for_two():
    """Three codes on 3 points: all peaking on point 0 -> 0; two on point 0 and one on point 2
    (4 cm away) -> the mean over the 6 ordered code pairs, 4 of which are 4 cm: 2.67 cm."""
    from vmao_model.sampling import argmax_spread

    xyz = torch.tensor([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.04, 0.0, 0.0]])
    one = torch.tensor([[0.9, 0.1, 0.0]]).T.expand(3, 2)  # [N, 2]
    assert argmax_spread(torch.stack([one, one, one]), xyz) == 0.0
    other = torch.tensor([[0.0, 0.1, 0.9]]).T.expand(3, 2)
    assert argmax_spread(torch.stack([one, one, other]), xyz) == pytest.approx(0.04 * 4 / 6)
    with pytest.raises(ValueError, match="K >= 2"):
        argmax_spread(one[None], xyz)


def test_best_pairs_within_looks_further_when_a_map_has_no_feasible_pair_among_its_best_points():
    """100 points 1 mm apart on a line, the most probable first: no two of the 16 best are 5-6 cm
    apart, so the search widens (once, to 64) and finds the pair that is."""
    from vmao_model.sampling import best_pairs_within

    xyz = torch.zeros(100, 3)
    xyz[:, 0] = torch.arange(100) * 0.001
    logits = (-0.1 * torch.arange(100.0)).view(1, 100, 1).expand(1, 100, 2).contiguous()
    pairs, ok = best_pairs_within(logits, xyz, (0.05, 0.06), k=2, candidates=16, with_feasible=True)
    d = (xyz[pairs[0, :, 0]] - xyz[pairs[0, :, 1]]).norm(dim=-1)
    assert ok.all() and ((d >= 0.05 - 1e-6) & (d <= 0.06 + 1e-6)).all(), d
    assert sorted(pairs[0].tolist()) == [[0, 50], [50, 0]]  # the most probable such pairs


def test_distinct_draws_keep_the_codes_pairs_apart_and_feasible():
    """Three codes that decode to one map (a collapsed posterior) get three pairs at least 1 cm apart,
    each the best such feasible pair; a code with none takes its best pair."""
    from vmao_model.sampling import distinct_draws

    xyz = torch.zeros(8, 3)
    xyz[:, 0] = torch.tensor([0.0, 0.002, 0.005, 0.007, 0.02, 0.022, 0.04, 0.042])
    ranked = torch.tensor([[0, 1], [2, 3], [4, 5], [6, 7]]).expand(3, -1, -1)  # midpoints 1, 6, 21, 41 mm
    feasible = torch.ones(3, 4, dtype=torch.bool)
    assert distinct_draws(ranked, feasible, xyz, 0.01).tolist() == [[0, 1], [4, 5], [6, 7]]
    feasible[1, 2] = False  # code 1 may not take pair 2: it takes pair 3, code 2 then pair 2
    assert distinct_draws(ranked, feasible, xyz, 0.01).tolist() == [[0, 1], [6, 7], [4, 5]]
    feasible[2, 2] = False  # nothing feasible left 1 cm from the others for code 2: its best pair
    assert distinct_draws(ranked, feasible, xyz, 0.01).tolist() == [[0, 1], [6, 7], [0, 1]]


def test_code_pool_keeps_the_codes_with_the_most_mass_inside_the_mask(tiny_config, scene):
    """code_pool=3: 3k codes are drawn and the k whose maps put the most probability inside the mask
    are kept, in draw order; code_pool=1 is the plain draw."""
    xyz, rgb, mask = scene
    torch.manual_seed(0)
    model = ContactCVAE(tiny_config)
    k = 4
    idx, _ = sample_contact_tuples(model, xyz, rgb, mask, k=k, generator=torch.Generator().manual_seed(3),
                                   code_pool=3)
    z = model.sample_z(3 * k, torch.Generator().manual_seed(3))
    model.eval()
    with torch.no_grad():
        logits = model(xyz.expand(3 * k, -1, -1), rgb.expand(3 * k, -1, -1), z=z).logits  # [3k, N, 2]
    mass = (torch.sigmoid(logits) * mask.view(1, -1, 1)).sum((1, 2))
    keep = sorted(sorted(range(3 * k), key=lambda c: -mass[c].item())[:k])
    assert len(set(keep)) == k and keep != list(range(k))  # the pool changes which codes are used
    logits[:, ~mask] = float("-inf")
    assert torch.equal(idx, logits.argmax(1)[keep])
    plain, _ = sample_contact_tuples(model, xyz, rgb, mask, k=k, generator=torch.Generator().manual_seed(3))
    assert torch.equal(plain, logits.argmax(1)[:k])
    with pytest.raises(ValueError, match="code_pool"):
        sample_contact_tuples(model, xyz, rgb, mask, k=k, code_pool=0)
