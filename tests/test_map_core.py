"""Unit tests of the map core: one-blob, decoders and their file, rendering weights, Mapper counters (Eq. 4)."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from udon_mesh.config import DecoderConfig, MapConfig
from udon_mesh.data.frame import Frame, Intrinsics, SceneBounds
from udon_mesh.errors import DecoderFileError
from udon_mesh.map.decoders import Decoders, load_decoders, save_decoders
from udon_mesh.map.oneblob import OneBlob
from udon_mesh.optim.keyframes import KeyframeBuffer
from udon_mesh.optim.losses import rendering_losses
from udon_mesh.optim.mapper import Mapper
from udon_mesh.optim.rays import RayBatch, frame_rays, sample_depths
from udon_mesh.optim.render import sample_field, sample_field_needed, sdf_to_weights

BOUNDS = SceneBounds((-2.0, -2.0, -1.0), (2.0, 2.0, 3.0))
SMALL = MapConfig()
SMALL = replace(
    SMALL, grid=replace(SMALL.grid, log2_table_size=12, voxel_size=0.1), mapper=replace(SMALL.mapper, rays_per_step=256)
)


def wall_frame(index=0, depth_m=2.0):
    k = Intrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)
    rgb = np.zeros((48, 64, 3), np.float32)
    rgb[..., 0] = (np.arange(64)[None, :] // 8) % 2
    depth = np.full((48, 64), depth_m, np.float32)
    depth[:4] = 0.0  # a strip without depth
    return Frame(index, rgb, depth, np.eye(4), k)


def test_oneblob_shape_and_peak():
    enc = OneBlob(16)
    x = torch.tensor([[0.0, 0.5, 1.0], [0.03125, 0.25, 0.75]])
    out = enc(x)
    assert out.shape == (2, 48)
    # the bin whose centre is nearest to the coordinate has the largest value
    assert int(out[1, :16].argmax()) == 0 and int(out[1, 16:32].argmax()) == 3 and int(out[1, 32:].argmax()) == 11


def test_decoder_shapes():
    dec = Decoders(DecoderConfig(), grid_dim=32)
    with torch.no_grad():
        sdf, rgb = dec(torch.rand(5, 3), torch.randn(5, 32))
    assert sdf.shape == (5,) and rgb.shape == (5, 3)
    assert all(m.bias is None for m in dec.modules() if isinstance(m, torch.nn.Linear))
    assert float(rgb.min()) >= 0.0 and float(rgb.max()) <= 1.0


def test_decoder_file_round_trip_and_mismatch(tmp_path):
    dec = Decoders(DecoderConfig(), grid_dim=32)
    path = tmp_path / "dec.pt"
    save_decoders(dec, path, meta={"note": "test"})
    back = load_decoders(DecoderConfig(), 32, path)
    assert torch.equal(back.geometry[0].weight, dec.geometry[0].weight)
    assert not any(p.requires_grad for p in back.parameters())
    with pytest.raises(DecoderFileError, match="hidden: file has 32, config needs 16"):
        load_decoders(DecoderConfig(hidden=16), 32, path)
    with pytest.raises(DecoderFileError, match="grid_dim"):
        load_decoders(DecoderConfig(), 24, path)
    with pytest.raises(DecoderFileError, match="not found"):
        load_decoders(DecoderConfig(), 32, tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(DecoderFileError, match="unreadable"):
        load_decoders(DecoderConfig(), 32, tmp_path / "junk.pt")


def test_packaged_decoders_match_default_config():
    cfg = MapConfig()
    dec = load_decoders(cfg.decoder, cfg.grid.n_levels * cfg.grid.n_features)
    assert dec.meta.get("train_scenes"), "packaged decoders must record their training scenes"


def test_weights_peak_at_surface_and_render_depth():
    tr = 0.1
    depth = torch.tensor([1.0, 2.5])
    z = torch.linspace(0.05, 4.0, 400).expand(2, -1)
    sdf = (depth[:, None] - z) / tr  # analytic plane SDF in truncation units
    w = sdf_to_weights(sdf, z, tr)
    assert torch.allclose(w.sum(1), torch.ones(2), atol=1e-5)
    assert torch.allclose((w * z).sum(1), depth, atol=0.01)


def test_sample_depths_are_co_slams_perturbed_samples():
    """Co-SLAM render_rays: n_stratified depths over [near, far] and n_surface within +-range of the depth (over
    [near, far] without depth), sorted, each moved inside the interval between the midpoints to its neighbours."""
    cfg = MapConfig().render
    d = torch.tensor([1.0, 0.0, 3.0])
    z = sample_depths(d, cfg, torch.Generator().manual_seed(0))
    assert z.shape == (3, cfg.n_stratified + cfg.n_surface)
    assert bool((z[:, 1:] >= z[:, :-1]).all())
    for ray, depth in enumerate(d.tolist()):
        strat = np.linspace(cfg.near, cfg.far, cfg.n_stratified)
        surf = (
            depth + np.linspace(-cfg.surface_range, cfg.surface_range, cfg.n_surface)
            if depth > 0
            else np.linspace(cfg.near, cfg.far, cfg.n_surface)
        )
        z0 = np.sort(np.concatenate([strat, surf]))
        mids = (z0[1:] + z0[:-1]) / 2
        lower, upper = np.concatenate([z0[:1], mids]), np.concatenate([mids, z0[-1:]])
        got = z[ray].numpy()
        assert np.all(got >= lower - 1e-6) and np.all(got <= upper + 1e-6)
        assert not np.allclose(got, z0)  # perturbed


class OnesTerm:
    """A consensus term with gradient 1 everywhere (so any leak into the counters would show)."""

    def value_and_grad(self, theta):
        return {"dual": float(theta.sum()), "l2": 0.0}, torch.ones_like(theta)


def _mapper(seed=0):
    dec = Decoders(SMALL.decoder, SMALL.grid.n_levels * SMALL.grid.n_features)
    torch.manual_seed(0)
    for p in dec.parameters():
        torch.nn.init.normal_(p, std=0.3)
    m = Mapper(SMALL, BOUNDS, dec, grid_seed=seed)
    m.add_frame(wall_frame())
    return m


def test_counters_count_steps_with_nonzero_objective_gradient():
    m = _mapper()
    expected = torch.zeros_like(m.counters)
    for _ in range(4):
        m.primal_step(None)
        expected += (m.theta.grad != 0).to(torch.int32)  # grad after the step = grad of L_obj (no consensus)
    assert torch.equal(m.counters, expected)
    assert int(m.counters.max()) <= 4 and int((m.counters > 0).sum()) > 0
    assert int((m.counters == 0).sum()) > 0  # unobserved parameters stay at zero


def test_counters_ignore_the_consensus_gradient():
    plain, with_term = _mapper(), _mapper()
    plain.primal_step(None)
    stats = with_term.primal_step(OnesTerm())
    assert torch.equal(plain.counters, with_term.counters)
    assert stats["dual"] != 0.0
    # the consensus gradient did reach the optimiser: the maps differ everywhere, even where L_obj is silent
    silent = plain.counters == 0
    assert bool((plain.theta[silent] != with_term.theta[silent]).all())


def test_mapper_state_round_trip_continues_identically():
    a = _mapper()
    for _ in range(2):
        a.primal_step(None)
    state = a.state_dict()
    b = _mapper(seed=5)
    b.load_state_dict(state)
    sa, sb = a.primal_step(None), b.primal_step(None)
    assert sa == sb and torch.equal(a.theta, b.theta) and torch.equal(a.counters, b.counters)


def _float_keyframes(frames, fraction, seed):
    """The plain float32 layout the buffer replaces: every kept ray with its own origin (the reference)."""
    gen = torch.Generator().manual_seed(seed)
    kept = []
    for rays in frames:
        idx = torch.randperm(len(rays), generator=gen)[: max(1, int(round(len(rays) * fraction)))]
        kept.append(rays.index(idx))
    return RayBatch.cat(kept), gen


def _same_rays(a, b):
    return all(torch.equal(getattr(a, f), getattr(b, f)) for f in ("origins", "dirs", "rgb", "depth"))


@pytest.mark.parametrize("eight_bit", [True, False], ids=["8-bit colours", "float colours"])
def test_keyframe_buffer_samples_exactly_the_float32_rays(eight_bit):
    frames = []
    for i in range(3):
        f = wall_frame(i, depth_m=1.5 + i)
        f.c2w[:3, 3] = [0.1 * i, -0.2, 0.3]
        f.rgb[:] = np.random.default_rng(i).integers(0, 256, f.rgb.shape) / np.float32(255.0)
        if not eight_bit and i == 1:
            f.rgb[:] *= np.float32(0.999)  # not codes / 255: the buffer keeps float32 colours, for every keyframe
        frames.append(frame_rays(f))
    want, gen_want = _float_keyframes(frames, 0.05, seed=7)
    buf, gen = KeyframeBuffer(0.05), torch.Generator().manual_seed(7)
    for rays in frames:
        buf.add(rays, gen)
    assert buf._merged().rgb.dtype == (torch.uint8 if eight_bit else torch.float32)
    for n in (5, 300):
        idx = torch.randint(len(want), (n,), generator=gen_want)
        assert _same_rays(buf.sample(n, gen), want.index(idx))
    back = KeyframeBuffer(0.05)
    back.load_state_dict(buf.state_dict())
    old_layout = KeyframeBuffer(0.05)  # a checkpoint written before the compact layout
    old_layout.load_state_dict(
        {"rays": {f: getattr(want, f) for f in ("origins", "dirs", "rgb", "depth")}, "n_keyframes": 3}
    )
    for other in (back, old_layout):
        g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
        assert len(other) == len(want) and _same_rays(other.sample(64, g1), buf.sample(64, g2))


def test_a_burst_of_frames_is_one_current_frame_drawn_from_all_and_feeds_the_keyframe_rule():
    """Mapper.add_frames (a live round slower than the camera): the current rays come from every frame of the
    burst, as many as one frame has; each frame counts for the keyframe rule; one frame is add_frame exactly."""
    one, burst = _mapper(), _mapper()  # both have seen frame 0 (a keyframe)
    frames = [wall_frame(i, depth_m=d) for i, d in ((1, 1.5), (2, 2.0), (3, 2.5))]
    one.add_frame(frames[-1])
    burst.add_frames(frames)
    assert len(burst.current) == len(one.current) == 64 * 48
    assert sorted(torch.unique(burst.current.depth).tolist()) == [0.0, 1.5, 2.0, 2.5]  # rays of all three
    assert burst.frames_seen == 4 and one.frames_seen == 2 and burst.keyframes.n_keyframes == 1
    single = _mapper()
    single.add_frames([frames[-1]])
    assert torch.equal(single.current.depth, one.current.depth) and torch.equal(single.current.dirs, one.current.dirs)


@pytest.mark.parametrize("backend", ["torch", "auto"])
def test_samples_left_out_change_no_loss_and_no_gradient(backend):
    """sample_field_needed against every sample evaluated: the same loss terms to the bit, the same gradient up
    to the order of its sums, zero in the same entries; on a fresh map (no surface: every ray needs a second
    pass) and after some mapping (most rays settled by the first), rays without depth included."""
    cfg = replace(SMALL, grid=replace(SMALL.grid, backend=backend), decoder=replace(SMALL.decoder, backend=backend))
    # a small cube and batch: the pure-PyTorch step is slow and neither is what this tests
    cfg = replace(cfg, loss=replace(cfg.loss, smooth_points=8), mapper=replace(cfg.mapper, rays_per_step=128))
    mapper = Mapper(cfg, BOUNDS)
    tr = cfg.render.truncation
    for frame in range(4):
        mapper.add_frame(wall_frame(frame, depth_m=1.5 + 0.2 * frame))
        for _ in range(8 if frame else 0):
            mapper.primal_step(None)
        rays = mapper.sample_batch()
        z = sample_depths(rays.depth, cfg.render, mapper.generator)
        results = []
        for evaluate in (
            lambda: sample_field(mapper.field, rays, z),
            lambda: sample_field_needed(mapper.field, rays, z, tr),
        ):
            mapper.theta.grad = None
            sdf, rgb = evaluate()
            terms = rendering_losses(sdf, rgb, z, rays, cfg.loss, tr, "auto" if backend == "auto" else "torch")
            torch.stack(list(terms.values())).sum().backward()
            results.append(({k: float(v.detach()) for k, v in terms.items()}, mapper.theta.grad.clone(), sdf.detach()))
        (all_terms, all_grad, all_sdf), (needed_terms, needed_grad, needed_sdf) = results
        left_out = float(((needed_sdf == 0) & (all_sdf != 0)).float().mean())
        if frame == 0:
            assert left_out == 0.0  # a fresh map has no surface: every sample is evaluated
        if frame == 3:
            assert left_out > 0.25  # a surface: most samples behind it are left out
        assert needed_terms == all_terms
        torch.testing.assert_close(needed_grad, all_grad, rtol=1e-5, atol=1e-6 * float(all_grad.abs().max()))
        assert torch.equal(needed_grad != 0, all_grad != 0) and bool((all_grad != 0).any())
