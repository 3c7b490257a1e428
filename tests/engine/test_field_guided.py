"""The guided field: the contracted scene, the proposal sampler, depth supervision."""

import numpy as np
import pytest
import torch

from engine.config import FieldConfig
from engine.core.camera import pixel_centres
from engine.errors import EngineError
from engine.field.losses import depth_terms, interlevel
from engine.field.model import FieldSpec, GridField, ProposalField
from engine.field.render import Rays, Sampling, render_proposal
from engine.field.scene import INNER, Region, contract, ray_span, region_of_points
from engine.field.train import Trainer
from engine.mvs.maps import DepthMap
from tests.field_scene import sphere_depth, sphere_set

REGION = Region((0.5, 0.0, 0.0), (1.0, 2.0, 1.0))


def test_contraction_keeps_the_region_and_pulls_far_points_into_the_shell():
    centre, half = REGION.tensors("cpu")
    x = torch.tensor(
        [
            [1.0, -1.0, 0.25],  # y = (0.5, -0.5, 0.25): inside
            [1.5, 1.0, 0.0],  # y = (1, 0.5, 0): on the region's face
            [4.5, 0.0, 0.0],  # y = (4, 0, 0): the shell
            [0.5, -8.0, 2.0],  # y = (0, -4, 2): |y|_inf = 4
            [1e9, 0.0, 0.0],
        ]
    )
    got = contract(x, centre, half)
    shell = INNER + (1 - INNER) * (1 - 1 / 4)  # 0.9375 at |y|_inf = 4
    expected = torch.tensor(
        [
            [INNER * 0.5, -INNER * 0.5, INNER * 0.25],
            [INNER, INNER * 0.5, 0.0],
            [shell, 0.0, 0.0],
            [0.0, -shell, shell / 2],
            [1.0, 0.0, 0.0],
        ]
    )
    assert torch.allclose(got, expected, atol=1e-6)
    # continuous across the region's face and monotonic outwards
    r = torch.linspace(0.5, 50.0, 500)
    line = contract(torch.stack([0.5 + r, torch.zeros_like(r), torch.zeros_like(r)], 1), centre, half)[:, 0]
    assert (line[1:] > line[:-1]).all() and float(line.max()) < 1.0


def test_the_field_reads_its_grid_at_the_contracted_point():
    spec = FieldSpec(
        levels=2, finest_resolution=16, contracted=True, region_centre=REGION.centre, region_half=list(REGION.half)
    )  # a list, as read back from JSON
    field = GridField(spec)
    assert spec.region_half == (1.0, 2.0, 1.0)
    x = torch.tensor([[4.5, 0.0, 0.0], [0.5, 0.0, 0.0]])
    assert torch.allclose(field.frame(x), contract(x, *REGION.tensors("cpu")))
    moved = GridField(FieldSpec(levels=2, finest_resolution=16))
    moved.load_state_dict(field.state_dict())  # the region is the spec's, not a weight
    assert torch.allclose(moved.frame(x), x)


def test_ray_span_is_linear_in_the_region_and_in_disparity_beyond():
    rays = torch.tensor([[-3.5, 0.0, 0.0]]), torch.tensor([[1.0, 0.0, 0.0]])
    span = ray_span(*rays, torch.tensor([1.0]), REGION)
    # the region spans x in [-0.5, 1.5]: the ray leaves it at t = 5; the far box (256 x) at 3.5 + 0.5 + 256
    assert float(span.mid) == pytest.approx(5.0) and float(span.far) == pytest.approx(260.0)
    s = torch.tensor([[0.0, 0.25, 0.5, 0.75, 1.0]])
    t = span.t_of(s)[0]
    assert torch.allclose(t, torch.tensor([1.0, 3.0, 5.0, 1 / (0.5 / 5 + 0.5 / 260), 260.0]), rtol=1e-5)


def test_region_of_points_pads_the_box_and_keeps_a_thin_axis_deep():
    rng = np.random.default_rng(0)
    wall = np.stack([rng.uniform(-1, 1, 5000), rng.uniform(0, 0.5, 5000), np.zeros(5000)], 1)
    region = region_of_points(wall, low=0, high=100, pad=0.1)
    shrunk = region_of_points(wall, low=0, high=100, pad=0.1, cameras=np.array([[1.1, 0.25, 0.0]]))
    assert shrunk.half[0] < 1.1 and shrunk.half[0] > 1.0  # shrunk until the camera at x = 1.1 is outside
    assert region.centre == pytest.approx((0, 0.25, 0), abs=0.01)
    assert region.half[0] == pytest.approx(1.2, abs=0.01) and region.half[1] == pytest.approx(0.3, abs=0.01)
    assert region.half[2] == pytest.approx(0.25 * region.half[0])  # no thinner than a quarter of the longest


class _Wall(torch.nn.Module):
    """A planted surface: density 400 for x in [1, 1.05] (the rays below hit it at t = 3)."""

    spec = FieldSpec(contracted=True)

    def forward(self, x, d, semantic=True):
        inside = ((x[:, 0] >= 1.0) & (x[:, 0] <= 1.05)).float()
        return {"sigma": 400.0 * inside, "rgb": torch.full((len(x), 3), 0.5)}


def _rays(count: int) -> Rays:
    g = torch.Generator().manual_seed(0)
    origins = torch.cat([torch.full((count, 1), -2.0), (torch.rand(count, 2, generator=g) - 0.5)], 1)
    return Rays(
        origins,
        torch.tensor([[1.0, 0.0, 0.0]]).expand(count, 3).contiguous(),
        torch.full((count,), 0.2),
        torch.full((count,), 10.0),
    )


def test_proposal_sampler_concentrates_the_fields_samples_near_a_planted_surface():
    torch.manual_seed(0)
    proposal = ProposalField(FieldSpec(contracted=True, proposal_resolution=32))
    optimizer = torch.optim.Adam(proposal.parameters(), lr=1e-2, eps=1e-15)
    sampling = Sampling(0, 12, mode="proposal", n_proposal=(64,))
    rays = _rays(256)

    def near_share() -> float:
        with torch.no_grad():
            t = render_proposal(proposal, _Wall(), rays, sampling, jitter=False)["t"]
        return float(((t - 3.0).abs() < 0.15).float().mean())

    before = near_share()
    for _ in range(150):
        out = render_proposal(proposal, _Wall(), rays, sampling)
        loss = interlevel(out["s"], out["fine"]["weights"], *out["proposals"][0])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = near_share()
    assert before < 0.1  # 12 samples spread from t = 0.2 to the far shell
    assert after > 0.5, (before, after)  # most of them now within 0.15 of the surface
    with torch.no_grad():
        fine = render_proposal(proposal, _Wall(), rays, sampling, jitter=False)["fine"]
    assert float(fine["opacity"].min()) > 0.98
    assert torch.allclose(fine["depth"], torch.full((256,), 3.0), atol=0.03)


def test_interlevel_is_zero_when_the_proposal_bounds_the_weights_and_counts_what_it_misses():
    edges = torch.tensor([[0.0, 0.25, 0.5, 0.75, 1.0]])
    fine_edges = torch.tensor([[0.0, 0.1, 0.3, 0.6, 1.0]])
    fine = torch.tensor([[0.0, 0.4, 0.5, 0.1]])
    # the fine interval [0.1, 0.3] overlaps proposal bins 0-1, [0.3, 0.6] bins 1-2, [0.6, 1] bins 2-3
    covering = torch.tensor([[0.2, 0.3, 0.3, 0.2]])
    assert float(interlevel(fine_edges, fine, edges, covering)) == 0.0
    short = torch.tensor([[0.0, 0.1, 0.1, 0.0]])  # bounds 0.1, 0.2, 0.1: misses 0.3 and 0.3
    assert float(interlevel(fine_edges, fine, edges, short)) == pytest.approx(0.3**2 / 0.4 + 0.3**2 / 0.5, rel=1e-5)


def test_depth_terms_count_fog_in_front_and_the_expected_depth_error():
    t = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    ends = torch.tensor([[1.5, 2.5, 3.5, 4.5]])
    weights = torch.tensor([[0.2, 0.0, 0.7, 0.0]])  # 0.2 of fog at t = 1, 0.7 on the surface, 0.1 open
    terms = depth_terms(weights, t, ends, torch.tensor([3.0]), torch.tensor([1.0]), margin=0.02)
    assert float(terms["free"]) == pytest.approx(0.2 + 0.1)
    expected = (0.2 * 1 + 0.7 * 3) / 0.9
    relative = abs(expected - 3.0) / 3.0
    assert float(terms["depth"]) == pytest.approx(relative - 0.01, rel=1e-4)  # Huber's linear part / margin
    none = depth_terms(weights, t, ends, torch.tensor([float("nan")]), torch.tensor([0.0]))
    assert float(none["free"]) == 0.0 and float(none["rays"]) == 0.0


def _plane_set():
    """The sphere scene's cameras, each with a depth map of a plane: z-depth 2.3 everywhere
    (a wall across each view), and a hole (NaN) in the middle third."""
    data = sphere_set(count=6, size=(32, 24))
    maps = []
    for i in data.train_views:
        camera = data.views[i].camera
        depth = np.full((24, 32), 2.3, np.float32)
        depth[8:16, 10:22] = np.nan
        maps.append(
            DepthMap(
                data.views[i].name,
                camera,
                depth,
                np.zeros((24, 32, 3), np.float32),
                np.where(np.isfinite(depth), 1.0, 0.0).astype(np.float32),
            )
        )
    data.attach_depths(maps)
    return data


def test_depth_loss_pulls_a_fields_expected_depth_to_a_planted_plane():
    """A fresh field trained on the depth terms alone (with the proposal following it):
    rays whose maps say "a surface at t = 3" end there, opaque, with no fog in front."""
    torch.manual_seed(0)
    spec = FieldSpec(levels=3, finest_resolution=32, contracted=True, proposal_resolution=32)
    field, proposal = GridField(spec), ProposalField(spec)
    optimizer = torch.optim.Adam(list(field.parameters()) + list(proposal.parameters()), lr=1e-2, eps=1e-15)
    sampling = Sampling(0, 12, mode="proposal", n_proposal=(64,))
    rays = _rays(256)
    measured = torch.full((256,), 3.0)
    for _ in range(200):
        out = render_proposal(proposal, field, rays, sampling, semantic=False)
        terms = depth_terms(out["fine"]["weights"], out["t"], out["t_edges"][:, 1:], measured, torch.ones(256))
        loss = terms["free"] + terms["depth"] + interlevel(out["s"], out["fine"]["weights"], *out["proposals"][0])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        out = render_proposal(proposal, field, rays, sampling, jitter=False, semantic=False)
        terms = depth_terms(out["fine"]["weights"], out["t"], out["t_edges"][:, 1:], measured, torch.ones(256))
    depth = out["fine"]["depth"]
    assert float((depth - 3.0).abs().median()) < 0.03  # within 1 % of the plane
    assert float(out["fine"]["opacity"].median()) > 0.95
    assert float(terms["free"]) < 0.1  # little weight in front of it, little left open


def test_a_training_step_uses_the_depth_maps():
    data = _plane_set()
    assert data.depth_views == len(data.train_views) and data.has_depth
    trainer = Trainer(data, FieldConfig(steps=10, batch_rays=256, levels=2, finest_resolution=16))
    terms = trainer.train_step()
    assert terms["depth_error"] > 1  # a fresh field's rays end far from the maps' plane (> the Huber width)
    assert terms["samples_per_ray"] == 12 + 3 and terms["proposal_samples"] == 64 + 32  # 3 on the measured depth
    off = Trainer(data, FieldConfig(steps=10, batch_rays=256, levels=2, finest_resolution=16, depth_weight=0.0))
    assert "depth_free" not in off.train_step()


def test_attach_depths_looks_maps_up_per_pixel_and_sets_the_region():
    data = _plane_set()
    batch = data.batch(torch.arange(0, 32 * 24))  # the first training photo, every pixel
    z = 2.3 * np.ones((24, 32))
    z[8:16, 10:22] = np.nan
    camera = data.views[data.train_views[0]].camera
    v, u = np.mgrid[0:24, 0:32]
    length = camera.ray_lengths(pixel_centres(u.ravel(), v.ravel()))
    got = batch.depth.numpy()
    assert np.allclose(got[np.isfinite(z.ravel())], (z.ravel() * length)[np.isfinite(z.ravel())], rtol=1e-5)
    assert np.isnan(got[~np.isfinite(z.ravel())]).all()
    assert data.region is not None and max(data.region.half) > 0.5


def test_proposal_sampler_needs_the_grid_field():
    with pytest.raises(EngineError, match="field.sampler proposal needs field.kind grid"):
        FieldConfig(kind="frequency").check()
    with pytest.raises(EngineError, match="must be counts of at least 2"):
        FieldConfig(proposal_samples=()).check()
    with pytest.raises(EngineError, match=r"^field.view_degree 5 is not a number of spherical-harmonic bands from 1"):
        FieldConfig(view_degree=5).check()


def test_the_colour_sees_as_many_view_bands_as_the_option_asks():
    """view_degree 1: the colour cannot change with the view direction; 2: it can, through 4 values."""
    x = torch.zeros(2, 3)
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    flat = GridField(FieldSpec(levels=2, finest_resolution=16, view_degree=1))
    assert flat.colour_net[0].in_features == flat.spec.geo_features + 1
    rgb = flat(x, d, semantic=False)["rgb"]
    assert torch.allclose(rgb[0], rgb[1])
    field = GridField(FieldSpec(levels=2, finest_resolution=16, view_degree=2))
    assert field.colour_net[0].in_features == field.spec.geo_features + 4
    rgb = field(x, d, semantic=False)["rgb"]
    assert not torch.allclose(rgb[0], rgb[1])
    assert FieldSpec().view_degree == 4  # fields saved before the option had 4 bands
    assert FieldConfig().view_degree == 2


def test_soft_labels_are_looked_up_per_ray_and_taught_to_the_semantic_head():
    """Probability maps at half the photos' size, 0.7 on the true class: each ray gets the
    nearest map pixel's distribution, and the semantic head learns the distribution: its
    rendered probability of the upper half's class stays well below what the same training
    on the hard masks (the argmax of those maps) gives."""
    maps = {}
    shares = {}
    for soft in (False, True):
        data = sphere_set(count=6, size=(32, 24))
        if soft:
            for i in data.train_views:
                view = data.views[i]
                truth = view.element[::2, ::2]  # 12 x 16
                element = np.full((12, 12, 16), 0.3 / 11, np.float32)
                for k in range(12):
                    element[k][truth == k] = 0.7
                damage = np.zeros((5, 12, 16), np.float32)
                damage[0] = 1.0
                maps[view.name] = {"element": element, "damage": damage}
            data.attach_probabilities(maps)
            assert data.soft_views == len(data.train_views) and data.has_labels
            batch = data.batch(torch.arange(0, 32 * 24))
            v, u = np.mgrid[0:24, 0:32]
            expected = maps[data.views[data.train_views[0]].name]["element"][:, v // 2, u // 2].reshape(12, -1).T
            assert np.allclose(batch.soft[:, :12].numpy(), expected, atol=1e-3)
        trainer = Trainer(
            data,
            FieldConfig(
                steps=150,
                batch_rays=512,
                levels=3,
                finest_resolution=32,
                semantic_weight=0.5,
                sampler="occupancy",
                occupancy_resolution=32,
            ),
        )
        for _ in range(150):
            trainer.train_step()
        render = trainer.render_view(data.train_views[0])
        probability = np.exp(render.semantic[..., :12])
        upper = data.views[data.train_views[0]].element == 5
        shares[soft] = float(np.median(probability[..., 5][upper]))
    assert shares[False] - shares[True] > 0.1, shares


def test_guided_training_learns_held_out_views_and_the_spheres_depth():
    """The proposal sampler with the sphere's exact depth maps on 7 training views: the
    held-out view is rendered well above a flat grey guess and its depth lands on the sphere."""
    data = sphere_set()
    maps = []
    for i in data.train_views:
        view = data.views[i]
        depth = sphere_depth(view)
        maps.append(
            DepthMap(
                view.name,
                view.camera,
                depth,
                np.zeros(depth.shape + (3,), np.float32),
                np.isfinite(depth).astype(np.float32),
            )
        )
    data.attach_depths(maps)
    assert max(data.region.half) < 0.8  # around the sphere (radius 0.5), not the cameras (2.5 away)
    # S3IM on, as in test_field.py's settings: on these 48 x 36 photos of colour bands the MSE
    # alone sits at the mean colour for the first few hundred steps (either sampler)
    trainer = Trainer(
        data,
        FieldConfig(
            steps=150, batch_rays=512, levels=3, finest_resolution=48, seed=0, s3im_weight=1.0, s3im_patch_height=32
        ),
    )
    for _ in range(150):
        trainer.train_step()
    result = trainer.evaluate()
    target = data.views[3].image / 255.0
    grey = -10 * np.log10(((target - target.mean()) ** 2).mean())
    assert result.psnr > grey + 6, (result.psnr, grey)
    render = result.views[0].render
    truth = sphere_depth(data.views[3])
    hit = np.isfinite(truth)
    camera = data.views[3].camera
    v, u = np.mgrid[0 : truth.shape[0], 0 : truth.shape[1]]
    length = camera.ray_lengths(pixel_centres(u.ravel(), v.ravel()))
    z = (render.depth.ravel() / length).reshape(truth.shape)
    # on the sphere, not in front of it or behind it: within 6 % of the camera's distance after
    # 150 steps on 48 x 36 photos (the benchmark measures the real figure on the bracket sample)
    assert float(np.median(np.abs(z[hit] - truth[hit]))) < 0.15


def test_the_field_benchmarks_vary_values_take_the_options_type():
    from engine.bench.field import vary_value

    assert vary_value("levels", "5") == 5 and isinstance(vary_value("levels", "5"), int)
    assert vary_value("s3im_weight", "1") == 1.0 and isinstance(vary_value("s3im_weight", "1"), float)
    assert vary_value("depth_guided", "false") is False and vary_value("sampler", "occupancy") == "occupancy"
    with pytest.raises(SystemExit, match=r"^--vary no_such: not a field option"):
        vary_value("no_such", "1")
    with pytest.raises(SystemExit, match=r"^--vary levels=2.5: the option takes a value of type int$"):
        vary_value("levels", "2.5")


def test_the_point_sampling_bound_is_perfect_on_a_ramp_and_low_on_fine_texture():
    """What a perfect field scores one ray a pixel: on a linear ramp the point sample at the small
    pixel's centre is its area average (no loss); on pixel-fine noise it is far from it."""
    from types import SimpleNamespace

    from engine.bench.field import point_sampling_bound
    from engine.field.data import View

    ramp = np.repeat(np.linspace(0, 255, 64)[None, :, None], 48, 0).repeat(3, 2).astype(np.uint8)
    noise = np.random.default_rng(0).integers(0, 256, (48, 64, 3)).astype(np.uint8)

    def photos(image):
        return SimpleNamespace(eval_views=[0], views=[View("photo", image, None)])

    assert point_sampling_bound(photos(ramp), 0.25) > 60
    assert point_sampling_bound(photos(noise), 0.25) < 20
