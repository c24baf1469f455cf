import cv2
import numpy as np
import pytest
import torch

from models.errors import ConfigError, ShapeError, WeightsError
from models.losses import embedding_distance_loss, reconstruction_loss
from models.mapper import (
    MapperConfig,
    MappingEncoder,
    embed_images,
    load_mapper,
    local_contrast,
    prepare_images,
    read_mapper_checkpoint,
    save_mapper,
    weights_version,
)

# a small config keeps these tests fast; the default architecture is covered below
SMALL = MapperConfig(image_width=104, image_height=32, latent_dim=16, channels=(8, 16, 16, 32))


def images(b: int, w: int = 416, h: int = 128, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (b, h // 8, w // 8, 3), dtype=np.uint8)
    return np.stack([cv2.resize(s, (w, h), interpolation=cv2.INTER_LINEAR) for s in small])


@pytest.fixture
def model() -> MappingEncoder:
    torch.manual_seed(0)
    return MappingEncoder(SMALL)


@torch.no_grad()
def test_default_architecture_shapes():
    m = MappingEncoder()
    x = torch.rand(2, 3, 64, 208)
    recon, mu, logvar = m.eval()(x)
    assert recon.shape == (2, 3, 64, 208)
    assert mu.shape == logvar.shape == (2, 128)
    assert float(recon.detach().min()) >= 0.0 and float(recon.detach().max()) <= 1.0
    # the service's per-frame cost is the encoder; keep it the small network it was sized as
    assert 0.5e6 < m.encoder_parameters() < 1.0e6


@torch.no_grad()
@pytest.mark.parametrize(("w", "h"), [(104, 32), (90, 30), (64, 64)])
def test_decoder_reproduces_any_input_size(w, h):
    conf = MapperConfig(image_width=w, image_height=h, latent_dim=8, channels=(8, 16, 16), extra_convs=(1,))
    recon, mu, _ = MappingEncoder(conf).eval()(torch.rand(3, 3, h, w))
    assert recon.shape == (3, 3, h, w)
    assert mu.shape == (3, 8)


def test_wrong_input_shape_says_what_it_got(model):
    with pytest.raises(ShapeError, match=r"expected \(B, 3, 32, 104\).*got \(2, 3, 64, 208\)"):
        model.encode(torch.rand(2, 3, 64, 208))
    with pytest.raises(ShapeError, match=r"got \(2, 7\)"):
        model.decode(torch.rand(2, 7))


def test_bad_config_is_a_config_error():
    with pytest.raises(ConfigError, match="multiple of groups"):
        MapperConfig(channels=(12, 16))
    with pytest.raises(ConfigError, match="extra_convs"):
        MapperConfig(channels=(8, 16), extra_convs=(5,))
    with pytest.raises(ConfigError, match="unknown input_norm 'hog'"):
        MapperConfig(input_norm="hog")
    with pytest.raises(ConfigError, match="contrast_sigma and contrast_floor must be positive"):
        MapperConfig(input_norm="local_contrast", contrast_floor=0.0)
    with pytest.raises(ConfigError, match=r"reaches 12 px \(3 x contrast_sigma\), more than the 16x12 image"):
        MapperConfig(image_width=16, image_height=12, channels=(8,), extra_convs=(), input_norm="both")
    assert MapperConfig(image_width=16, image_height=12, channels=(8,), extra_convs=()).input_norm == "none"


LCN = MapperConfig(
    image_width=104, image_height=32, latent_dim=16, channels=(8, 16, 16, 32), input_norm="local_contrast"
)


@torch.no_grad()
def test_the_local_contrast_input_does_not_see_a_change_of_light():
    """Per channel, another gain and offset (a change of exposure and a colour cast) leave the
    local-contrast encoder's code where it was; the plain encoder's moves."""
    x = prepare_images(images(2), LCN)
    lit = (x * torch.tensor([0.5, 0.7, 0.9]).view(1, 3, 1, 1) + torch.tensor([0.3, 0.1, 0.05]).view(1, 3, 1, 1)).clamp(
        0, 1
    )
    for config, moves in ((LCN, False), (SMALL, True)):
        torch.manual_seed(0)
        m = MappingEncoder(config).eval()
        a, b = m.embed(x), m.embed(lit)
        assert (float((a - b).norm(dim=1).max()) > 0.05) == moves, (config.input_norm, (a - b).norm(dim=1))


@torch.no_grad()
def test_local_contrast_keeps_a_flat_patch_flat_and_scales_detail_to_unit_spread():
    """Noise of 0.005 on a flat grey stays under a fifth of the unit scale (the floor), while a
    textured image comes out with a spread of about one whatever its contrast."""
    from models.mapper import _gaussian_taps

    taps = _gaussian_taps(4.0)
    assert abs(float(taps.sum()) - 1.0) < 1e-6 and len(taps) == 25
    flat = 0.5 + 0.005 * torch.randn(1, 3, 64, 208, generator=torch.Generator().manual_seed(0))
    assert float(local_contrast(flat, taps, 0.04).abs().mean()) < 0.2
    texture = prepare_images(images(1, 208, 64), LCN)
    for contrast in (1.0, 0.3):
        out = local_contrast(0.5 + contrast * (texture - 0.5), taps, 0.04)
        assert out.shape == texture.shape
        assert 0.6 < float(out.std()) < 1.2, (contrast, float(out.std()))


@torch.no_grad()
def test_both_inputs_give_the_encoder_six_channels_and_see_the_light_through_one_of_them():
    """``both``: the image and its local contrast, six channels into the first conv. With the
    image's half of that conv zeroed, a change of gain and offset leaves the code where it was:
    the contrast half sees none of it."""
    both = MapperConfig(**{**LCN.to_dict(), "input_norm": "both"})
    torch.manual_seed(0)
    m = MappingEncoder(both).eval()
    assert m.features[0].weight.shape[1] == 6
    x = prepare_images(images(2), both)
    assert m.embed(x).shape == (2, 16)
    m.features[0].weight[:, :3] = 0
    lit = x * 0.6 + 0.2
    torch.testing.assert_close(m.embed(lit), m.embed(x), atol=1e-4, rtol=0)


@torch.no_grad()
def test_the_log_domain_keeps_a_dark_frames_detail_where_the_linear_floor_flattens_it():
    """A frame at a tenth of its brightness (dusk): in the log domain its local contrast keeps
    the bright frame's pattern and strength; in the linear domain its detail falls under the
    floor and is flattened. A bad domain name is a config error; a checkpoint without the
    field is linear."""
    bright = prepare_images(images(2), LCN) * 0.8 + 0.1
    dark = bright * 0.1
    log = MapperConfig(**{**LCN.to_dict(), "contrast_domain": "log", "contrast_floor": 0.1})

    def kept(config: MapperConfig) -> tuple[float, float]:
        m = MappingEncoder(config).eval()
        a, b = m._local_contrast(bright).flatten(1), m._local_contrast(dark).flatten(1)
        return float(torch.nn.functional.cosine_similarity(a, b).min()), float((b.norm(dim=1) / a.norm(dim=1)).min())

    (log_cos, log_strength), (_, lin_strength) = kept(log), kept(LCN)
    assert log_cos > 0.95 and log_strength > 0.8, (log_cos, log_strength)
    assert lin_strength < 0.6, lin_strength
    with pytest.raises(ConfigError, match="unknown contrast_domain 'gamma'"):
        MapperConfig(contrast_domain="gamma")
    old = LCN.to_dict()
    old.pop("contrast_domain")
    assert MapperConfig.from_dict(old).contrast_domain == "linear"


def test_an_older_checkpoint_without_input_norm_loads_as_the_plain_input(model, tmp_path):
    """Checkpoints written before the option have no ``input_norm`` in their config."""
    config = SMALL.to_dict()
    for key in ("input_norm", "contrast_sigma", "contrast_floor"):
        config.pop(key)
    assert MapperConfig.from_dict(config).input_norm == "none"
    torch.manual_seed(0)
    lcn = MappingEncoder(LCN)
    back = load_mapper(save_mapper(lcn, tmp_path / "lcn.pt"))
    assert back.config.input_norm == "local_contrast"
    x = torch.rand(2, 3, 32, 104)
    with torch.no_grad():
        torch.testing.assert_close(back.embed(x), lcn.eval().embed(x), rtol=0, atol=0)


def _encoder_grad(m: MappingEncoder) -> float:
    g = m.features[0].weight.grad
    return 0.0 if g is None else float(g.abs().sum())


def _decoder_grad(m: MappingEncoder) -> float:
    g = m.to_image.weight.grad
    return 0.0 if g is None else float(g.abs().sum())


def test_gradients_reach_the_encoder_through_reconstruction(model):
    x = torch.rand(4, 3, 32, 104)
    recon, _, _ = model.train()(x)
    reconstruction_loss(recon, x).backward()
    assert _encoder_grad(model) > 0
    assert _decoder_grad(model) > 0


def test_gradients_reach_the_encoder_through_edl_alone(model):
    x = torch.rand(6, 3, 32, 104)
    E_i, E_a, E_b = model.train().embed(x).chunk(3)
    p = torch.tensor([[0.0, 0, 0], [0, 0, 1]])
    loss = embedding_distance_loss(E_i, E_a, E_b, p * 0, p * 2, p * 12)
    loss.backward()
    assert _encoder_grad(model) > 0
    # EDL acts on the code only: nothing flows into the decoder
    assert _decoder_grad(model) == 0.0


@torch.no_grad()
def test_variational_off_decoder_gets_mu_and_is_deterministic():
    torch.manual_seed(1)
    m = MappingEncoder(MapperConfig(**{**SMALL.to_dict(), "variational": False})).train()
    x = torch.rand(3, 3, 32, 104)
    r1, mu, _ = m(x)
    r2, _, _ = m(x)
    torch.testing.assert_close(r1, r2, rtol=0, atol=0)
    torch.testing.assert_close(r1, m.decode(mu), rtol=0, atol=0)


@torch.no_grad()
def test_variational_on_samples_in_training_and_uses_mu_in_eval(model):
    x = torch.rand(3, 3, 32, 104)
    model.train()
    r1, mu, logvar = model(x)
    r2, _, _ = model(x)
    # the encoder starts with sigma ~ 0.05 (see MappingEncoder.__init__), small but not zero
    assert float(logvar.mean()) == pytest.approx(-6.0, abs=1.0)
    assert not torch.equal(r1, r2)
    assert not torch.equal(r1, model.decode(mu))
    # the trainer's warm-up: no noise yet, so the decoder gets mu even in training mode
    r0, mu0, _ = model(x, noise_scale=0.0)
    torch.testing.assert_close(r0, model.decode(mu0), rtol=0, atol=0)
    model.eval()
    e1, mu_e, _ = model(x)
    e2, _, _ = model(x)
    torch.testing.assert_close(e1, e2, rtol=0, atol=0)
    torch.testing.assert_close(e1, model.decode(mu_e), rtol=0, atol=0)


def test_embedding_is_normalised_mu(model):
    x = torch.rand(5, 3, 32, 104)
    with torch.no_grad():
        e = model.eval().embed(x)
        mu, _ = model.encode(x)
    torch.testing.assert_close(e.norm(dim=1), torch.ones(5))
    torch.testing.assert_close(e, mu / mu.norm(dim=1, keepdim=True))
    raw = MappingEncoder(MapperConfig(**{**SMALL.to_dict(), "normalize_embedding": False}))
    raw.load_state_dict(model.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(raw.eval().embed(x), mu)


def test_embed_images_resizes_consistently_and_ignores_batching(model):
    big = images(7)  # the service's 416x128
    small = np.stack([cv2.resize(im, (104, 32), interpolation=cv2.INTER_AREA) for im in big])
    e_big = embed_images(model, big)
    assert e_big.shape == (7, 16) and e_big.dtype == np.float32
    np.testing.assert_allclose(embed_images(model, small), e_big, atol=1e-6)
    # GroupNorm, eval mode: a frame's embedding does not depend on its batch
    np.testing.assert_allclose(embed_images(model, big, batch_size=2), e_big, atol=1e-5)
    np.testing.assert_allclose(embed_images(model, big[3:4])[0], e_big[3], atol=1e-5)
    with torch.no_grad():
        ref = model.eval().embed(prepare_images(big, SMALL)).numpy()
    np.testing.assert_allclose(e_big, ref, atol=1e-6)


def test_embed_images_restores_training_mode_and_checks_input(model):
    model.train()
    embed_images(model, images(2))
    assert model.training
    with pytest.raises(ShapeError, match=r"got \(2, 128, 416\)"):
        embed_images(model, images(2)[..., 0])
    with pytest.raises(ShapeError, match="uint8"):
        prepare_images(images(2).astype(np.float32), SMALL)
    assert embed_images(model, np.zeros((0, 128, 416, 3), np.uint8)).shape == (0, 16)


def test_checkpoint_round_trip(model, tmp_path):
    x = torch.rand(3, 3, 32, 104)
    meta = {"training_data": {"sequences": ["00"], "keyframes": {"00": 12}}, "epochs": 3, "seed": 7}
    path = save_mapper(model, tmp_path / "sub" / "m.pt", meta)
    back = load_mapper(path)
    assert back.config == SMALL
    assert not back.training
    with torch.no_grad():
        torch.testing.assert_close(back(x)[0], model.eval()(x)[0], rtol=0, atol=0)
    assert back.metadata["training_data"] == meta["training_data"]
    assert back.metadata["epochs"] == 3 and back.metadata["seed"] == 7
    assert back.metadata["version"] == weights_version(model) == read_mapper_checkpoint(path).version
    assert len(back.metadata["version"]) == 12


def test_version_changes_with_the_weights(model):
    v0 = weights_version(model)
    assert weights_version(model) == v0  # deterministic
    with torch.no_grad():
        model.to_stats.bias[0] += 1e-6
    assert weights_version(model) != v0


def test_missing_and_garbage_checkpoints_are_weights_errors(model, tmp_path):
    with pytest.raises(WeightsError, match="not found"):
        load_mapper(tmp_path / "nope.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00not a checkpoint at all" * 10)
    with pytest.raises(WeightsError, match="not a readable torch checkpoint"):
        load_mapper(junk)
    other = tmp_path / "vo.pt"
    torch.save({"kind": "atdn.vo", "state_dict": {}}, other)
    with pytest.raises(WeightsError, match="not a mapper checkpoint"):
        load_mapper(other)
    bare = tmp_path / "bare.pt"
    torch.save(model.state_dict(), bare)
    with pytest.raises(WeightsError, match="not a mapper checkpoint"):
        load_mapper(bare)


def test_tampered_weights_are_detected(model, tmp_path):
    path = save_mapper(model, tmp_path / "m.pt")
    payload = torch.load(path, weights_only=True)
    payload["state_dict"]["to_stats.bias"][0] += 1.0
    torch.save(payload, path)
    with pytest.raises(WeightsError, match="hash to"):
        load_mapper(path)
    payload["config"]["latent_dim"] = 32  # weights no longer fit the config
    torch.save(payload, path)
    with pytest.raises(WeightsError, match="do not match"):
        load_mapper(path)
