"""The executor network: shapes and dtypes, the SPEC B3 initialisation, and one GRU pass per
forward call over the distinct mission prefixes (never per sample)."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_nets import TINY_NET

import jaxgrid
from jaxgrid import wrappers as W
from jaxgrid.build import build_state
from train.mission_gru import MissionGRU, chain_tree, prefix_forest, prefix_tree
from train.network import ActorCritic, NetworkConfig, dummy_obs, encode_view, init_params, param_count, rescale_view, widen_frames


@pytest.fixture(scope="module")
def net():
    return init_params(jax.random.key(0))


@pytest.fixture(scope="module")
def obs6():
    """Six stacked first observations of hand-built layouts with different missions."""
    missions = ["go to goal", "go to red ball", "pick up blue key", "toggle green box", "go to grey key", "pick up red ball"]
    objects = [("red ball", (5, 2)), ("blue key", (2, 5)), ("green box", (2, 1), "key"), ("grey key", (7, 7)), ("goal", (8, 8))]
    states = [build_state(n_rooms=1, objects=objects, agent=((2 + i, 3), i % 4), mission=m) for i, m in enumerate(missions)]
    states = jax.tree.map(lambda *xs: np.stack(xs), *states)
    return jax.vmap(W.stack_first)(jax.jit(jax.vmap(jaxgrid.observe))(states))


@pytest.mark.slow
def test_output_shapes(net):
    model, params = net
    batch = 37
    pi, value = jax.jit(lambda p, o: model.apply({"params": p}, o))(params, dummy_obs(batch))
    chex.assert_shape(pi.logits, (batch, jaxgrid.NUM_ACTIONS))
    chex.assert_shape(value, (batch,))
    chex.assert_type([pi.logits, value], [jnp.float32, jnp.float32])
    feats = jax.eval_shape(lambda p, o: model.apply({"params": p}, o, method=ActorCritic.features), params, dummy_obs(batch))
    chex.assert_shape(feats, (batch, 16 + 64 + 128))
    chex.assert_tree_all_finite((pi.logits, value))


def test_parameter_count_and_init(net):
    _, params = net
    # SPEC B3: "roughly 110k parameters (the GRU is about 62k of them)"
    assert 105_000 < param_count(params) < 115_000
    assert 60_000 < param_count(params["gru"]) < 64_000
    # every linear layer: unit-norm weight vector per output unit, zero bias
    for name, layer in [("direction", params["direction"])] + [
        (f"{head}/{k}", v) for head in ("actor", "critic") for k, v in params[head].items()
    ]:
        np.testing.assert_allclose(np.linalg.norm(layer["kernel"], axis=0), 1.0, rtol=1e-5, err_msg=name)
        assert not np.any(layer["bias"]), name
    # convolutions: orthogonal with gain sqrt(2) on the flattened (2*2*in, out) kernel
    for k, conv in params["image"].items():
        w = np.asarray(conv["kernel"]).reshape(-1, conv["kernel"].shape[-1])
        np.testing.assert_allclose(w.T @ w, 2.0 * np.eye(w.shape[1]), atol=1e-4, err_msg=k)


@pytest.mark.slow
def test_image_encoder_matches_a_native_convolution(net, obs6):
    """The conv sees (x, y) spatially and frames x channels (oldest first) as input channels,
    and the patch-matmul convolution equals XLA's: conv 2x2 -> relu -> maxpool 2 -> conv -> relu -> conv -> relu."""
    model, params = net
    image = obs6.image.at[:, :3].set(obs6.image[:, 3:])  # all four frames non-zero

    def reference(p, image):
        x = jnp.transpose(image, (0, 2, 3, 1, 4)).reshape(6, 7, 7, 12).astype(jnp.float32) / 255.0
        for i, name in enumerate(sorted(p)):
            x = jax.lax.conv_general_dilated(x, p[name]["kernel"], (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
            x = jax.nn.relu(x + p[name]["bias"])
            if i == 0:
                x = jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID")
        return x.reshape(6, -1)

    w = jax.random.normal(jax.random.key(5), (6, 64))
    encode = lambda p, im: model.apply({"params": {**params, "image": p}}, im, method=lambda m, im: m.image(im))  # noqa: E731

    @jax.jit  # one program for every result
    def check(p, image):
        grads = [jax.grad(lambda p, im: (jnp.tanh(f(p, im)) * w).sum())(p, image) for f in (encode, reference)]
        return encode(p, image), reference(p, image), grads, encode(p, image.astype(jnp.float32))

    got, want, grads, float_image = check(params["image"], image)
    chex.assert_shape(got, (6, 64))
    np.testing.assert_allclose(got, want, atol=1e-5)
    # the gradient too (the first layer's hand-written backward on the uint8 image, autodiff above it),
    # and the same numbers from a float image in [0, 1] (input_scale applies to floats as well)
    for a, b in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1])):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-4)
    np.testing.assert_allclose(float_image, got, atol=1e-5)


@pytest.mark.parametrize("width", [7, 6, 5])
def test_frame_stack_convolution_in_column_blocks(width):
    """The first layer's banded form, in blocks of output columns where the output width is even
    (7 and 5 wide) and in one block where it is odd (6): forward and kernel gradient equal XLA's."""
    from train.conv2x2 import _column_blocks, frame_stack_conv2x2

    assert _column_blocks(width) == (3 if width == 7 else 2 if width == 5 else 1)
    image = jax.random.randint(jax.random.key(0), (3, 4, width, width, 3), 0, 11).astype(jnp.uint8)
    kernel = jax.random.normal(jax.random.key(1), (2, 2, 12, 5))
    w = jax.random.normal(jax.random.key(2), (3, width - 1, width - 1, 5))

    def native(k):
        x = jnp.transpose(image, (0, 2, 3, 1, 4)).reshape(3, width, width, 12).astype(jnp.float32) / 255.0
        return jax.lax.conv_general_dilated(x, k, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))

    ours = lambda k: frame_stack_conv2x2(image, k, 1.0 / 255.0)  # noqa: E731

    @jax.jit  # one program for the four results (op by op, each op would compile on its own)
    def check(k):
        return [(f(k), jax.grad(lambda k: (jnp.tanh(f(k)) * w).sum())(k)) for f in (ours, native)]

    (y_ours, g_ours), (y_native, g_native) = check(kernel)
    np.testing.assert_allclose(y_ours, y_native, atol=1e-5)
    np.testing.assert_allclose(g_ours, g_native, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("width", [7, 6])
def test_fused_first_layer_pool_matches_autodiff(width):
    """conv + bias -> max-pool 2x2 (floor: a 5-wide conv output drops its last row and column) -> relu, fused
    with a hand-written backward: the same values and kernel and bias gradients as XLA's ops under autodiff,
    on real-looking inputs with tied windows (all-zero cells)."""
    from train.conv2x2 import frame_stack_conv_pool

    image = jax.random.randint(jax.random.key(0), (3, 4, width, width, 3), 0, 11).astype(jnp.uint8)
    image = image.at[:, :, :3, :3].set(0)  # tied windows: equal patches
    kernel = jax.random.normal(jax.random.key(1), (2, 2, 12, 5))
    bias = jax.random.normal(jax.random.key(2), (5,)) * 0.05
    p = (width - 1) // 2
    w = jax.random.normal(jax.random.key(3), (3, p, p, 5))

    def reference(k, b):
        x = jnp.transpose(image, (0, 2, 3, 1, 4)).reshape(3, width, width, 12).astype(jnp.float32) / 255.0
        y = jax.lax.conv_general_dilated(x, k, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")) + b
        y = jax.lax.reduce_window(y, -jnp.inf, jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID")
        return jax.nn.relu(y)

    ours = lambda k, b: frame_stack_conv_pool(image, k, b, 1.0 / 255.0)  # noqa: E731
    loss = lambda f: lambda k, b: (jnp.tanh(f(k, b)) * w).sum()  # noqa: E731

    @jax.jit
    def check(k, b):
        return [(f(k, b), jax.grad(loss(f), argnums=(0, 1))(k, b)) for f in (ours, reference)]

    (y_ours, g_ours), (y_ref, g_ref) = check(kernel, bias)
    np.testing.assert_allclose(y_ours, y_ref, atol=1e-6)
    for a, b in zip(g_ours, g_ref):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-4)


def _eqns_run(jaxpr, times: int = 1):
    """(eqn, how many times it runs) for every equation of a jaxpr and its sub-jaxprs (a scan's body: its length)."""
    for eqn in jaxpr.eqns:
        yield eqn, times
        inner_times = times * eqn.params.get("length", 1) if eqn.primitive.name == "scan" else times
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    yield from _eqns_run(inner, inner_times)


def hidden_matmul_rows(fn, *args, features: int = 128):
    """Rows of every (rows, H) @ (H, 3H) matmul fn runs, once per run (a scanned step once per level): the GRU's
    hidden steps."""
    jaxpr = jax.make_jaxpr(fn)(*args).jaxpr
    return [
        e.invars[0].aval.shape[0]
        for e, times in _eqns_run(jaxpr)
        if e.primitive.name == "dot_general" and e.invars[1].aval.shape == (features, 3 * features)
        for _ in range(times)
    ]


@pytest.mark.parametrize("batch", [8, 640])
def test_gru_runs_once_per_distinct_mission_prefix(net, batch):
    model, params = net
    tree = prefix_tree(jaxgrid.MISSION_TOKENS)
    rows = hidden_matmul_rows(lambda p, o: model.apply({"params": p}, o), params, dummy_obs(batch))
    # 32 token steps, each over the distinct prefixes of that length of the 55 missions, whatever the batch size
    assert len(rows) == 32 and sum(rows) == tree.num_nodes
    assert rows[0] == 3 and rows[-1] == jaxgrid.NUM_MISSIONS  # "g", "p", "t" ... 55 distinct strings
    assert tree.num_nodes < 0.7 * 32 * jaxgrid.NUM_MISSIONS
    # restricted to the missions a task can produce (goto_goal: one chain)
    rows = hidden_matmul_rows(lambda p: model.apply({"params": p}, np.array([54]), method=ActorCritic.mission_table), params)
    assert rows == [1] * 32


def test_prefix_tree_structure():
    tokens = np.array([[1, 2, 3], [1, 2, 4], [1, 5, 0], [1, 2, 3]])
    tree = prefix_tree(tokens)
    assert tree.offsets == (0, 1, 3, 6)  # {1}, {12, 15}, {123, 124, 150}
    np.testing.assert_array_equal(tree.parents[1], [0, 0])
    np.testing.assert_array_equal(tree.parents[2], [0, 0, 1])
    np.testing.assert_array_equal(tree.leaf, [0, 1, 2, 0])  # duplicates share a leaf
    np.testing.assert_array_equal(tokens[tree.node_row, tree.node_step], [1, 2, 5, 3, 4, 0])
    assert prefix_tree(tokens.copy()) is tree  # cached: one custom_vjp per token table
    assert chain_tree(3, 4).parents[1:] == (None,) * 3
    with pytest.raises(ValueError, match="shape"):
        prefix_tree(np.zeros(3, np.int32))


@pytest.mark.slow
def test_mission_table_gathers_each_samples_own_mission(net, obs6):
    model, params = net

    @jax.jit
    def check(p, obs):
        table = model.apply({"params": p}, method=ActorCritic.mission_table)
        feats = model.apply({"params": p}, obs, table, method=ActorCritic.features)
        # the GRU run on each sample's own tokens, per sample
        own = MissionGRU(128).apply({"params": p["gru"]}, model.apply({"params": p}, obs.mission, method=lambda m, t: m.embed(t)))
        return feats[:, 80:], own, table

    from_table, own, table = check(params, obs6)
    np.testing.assert_allclose(from_table, own, atol=1e-5)
    # a table over a subset of missions has the same rows where it is defined
    ids = np.unique(np.asarray(obs6.mission_id))
    sub = jax.jit(lambda p: model.apply({"params": p}, ids, method=ActorCritic.mission_table))(params)
    np.testing.assert_allclose(sub[ids], table[ids], atol=1e-6)


def test_gru_matches_pytorch_convention():
    """n = tanh(W_in x + b_in + r * (W_hn h + b_hn)), gates in r, z, n order (PyTorch's GRU)."""
    gru = MissionGRU(4)
    x = jax.random.normal(jax.random.key(1), (2, 3, 5))
    p = gru.init(jax.random.key(2), x)["params"]
    h = np.zeros((2, 4))
    sig = lambda v: 1 / (1 + np.exp(-v))  # noqa: E731
    for t in range(3):
        gi = np.asarray(x[:, t]) @ p["w_i"] + p["b_i"]
        gh = h @ p["w_h"] + p["b_h"]
        r, z = sig(gi[:, :4] + gh[:, :4]), sig(gi[:, 4:8] + gh[:, 4:8])
        n = np.tanh(gi[:, 8:] + r * gh[:, 8:])
        h = (1 - z) * n + z * h
    np.testing.assert_allclose(gru.apply({"params": p}, x), h, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("shared,groups", [(True, 1), (False, 1), (True, 2), (True, 3)])
def test_gru_hand_written_gradient_matches_autodiff(shared, groups):
    from train.mission_gru import _chain_tokens, _forest_gru_forward, forest_gru_recurrence

    tokens = np.array([[1, 2, 3, 0, 0], [1, 2, 4, 0, 0], [1, 5, 0, 0, 0], [1, 2, 3, 0, 0], [2, 1, 1, 0, 0]])
    forest = prefix_forest(tokens if shared else _chain_tokens(*tokens.shape), groups)
    k = jax.random.split(jax.random.key(4), 3)
    w_h = jax.random.normal(k[0], (8, 24)) * 0.3
    b_h = jax.random.normal(k[1], (24,)) * 0.3
    proj = jax.random.normal(k[2], (groups, forest.offsets[-1], 24))
    # only the real slots count (padded ones are never read)
    weight = np.zeros(forest.leaf.shape, np.float32)  # (groups, slots)
    weight[forest.row_group, forest.row_slot] = np.arange(1.0, 1.0 + len(tokens))
    loss = lambda f: lambda *a: (f(*a) ** 3 * weight[..., None]).sum()  # noqa: E731
    fns = (forest_gru_recurrence(forest), lambda *a: _forest_gru_forward(forest, *a)[0])
    got, want = jax.jit(lambda *a: [jax.grad(loss(f), argnums=(0, 1, 2))(*a) for f in fns])(w_h, b_h, proj)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_scanned_identity_levels_equal_the_unrolled_recurrence():
    from train.mission_gru import MIN_SCANNED_RUN, _segments, forest_gru_recurrence

    forest = prefix_forest(jaxgrid.MISSION_TOKENS, 2)
    scanned = [(s.start, s.stop) for s in _segments(forest, MIN_SCANNED_RUN) if s.scanned]
    assert scanned and all(s.stop - s.start >= MIN_SCANNED_RUN for s in _segments(forest, MIN_SCANNED_RUN) if s.scanned)
    assert not any(s.scanned for s in _segments(forest, 10**6))  # the reference: every level unrolled
    k = jax.random.split(jax.random.key(5), 4)
    w_h, b_h = jax.random.normal(k[0], (8, 24)) * 0.3, jax.random.normal(k[1], (24,)) * 0.3
    proj = jax.random.normal(k[2], (2, forest.offsets[-1], 24))
    w = jax.random.normal(k[3], forest.leaf.shape + (8,))
    fns = [forest_gru_recurrence(forest, run) for run in (MIN_SCANNED_RUN, 10**6)]
    loss = lambda f: lambda *a: (jnp.tanh(f(*a)) * w).sum()  # noqa: E731
    (got, d_got), (want, d_want) = jax.jit(
        lambda *a: [(f(*a), jax.grad(loss(f), argnums=(0, 1, 2))(*a)) for f in fns]
    )(w_h, b_h, proj)
    np.testing.assert_allclose(got, want, atol=1e-6)
    for g, r in zip(d_got, d_want):
        np.testing.assert_allclose(g, r, atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_gru_over_the_prefix_tree_equals_the_gru_per_sequence():
    tokens = np.array([[1, 2, 3, 0], [1, 2, 4, 0], [3, 1, 0, 0], [1, 2, 3, 0]])
    x = jax.random.normal(jax.random.key(1), (5, 6))[tokens]  # (4, 4, 6): embedded tokens
    gru = MissionGRU(8)
    p = gru.init(jax.random.key(2), x)["params"]

    @jax.jit
    def check(p):  # the prefix forest's and the per-sequence GRU, and their gradients
        return [(gru.apply({"params": p}, x, f), jax.grad(lambda p: (gru.apply({"params": p}, x, f) ** 2).sum())(p))
                for f in (prefix_forest(tokens), None)]  # fmt: skip

    (by_tree, d_tree), (per_sequence, d_seq) = check(p)
    np.testing.assert_allclose(by_tree, per_sequence, atol=1e-6)
    for a, b in zip(jax.tree.leaves(d_tree), jax.tree.leaves(d_seq)):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_prefix_forest_splits_into_padded_groups():
    tokens = jaxgrid.MISSION_TOKENS
    whole, halves = prefix_forest(tokens), prefix_forest(tokens, 2)
    assert whole.offsets == prefix_tree(tokens).offsets and whole.groups == 1
    # contiguous runs of the sorted missions: each half shares its prefixes, so it needs about half the nodes
    assert halves.groups == 2 and halves.offsets[-1] < 0.55 * whole.offsets[-1]
    # every mission has one slot, and its group's tree ends there
    assert sorted(zip(halves.row_group, halves.row_slot)) == sorted(set(zip(halves.row_group, halves.row_slot)))
    assert halves.leaf_sum.sum() == len(tokens)
    assert prefix_forest(tokens.copy(), 2) is halves
    # unshared (`mission_gru="scan"`): every mission its own chain, so every level after the first is an identity
    chains = prefix_forest(tokens, 2, shared=False)
    assert chains.offsets[-1] == -(-len(tokens) // 2) * tokens.shape[1] and all(p is None for p in chains.parents[1:])
    with pytest.raises(ValueError, match="groups"):
        prefix_forest(tokens[:1], 2)


def _table_and_grad(net, groups: int, mission_gru: str = "forest"):
    """The mission table of all 55 missions with the GRU in `groups` groups, and a loss's gradient through it."""
    _, params = net
    model = ActorCritic(NetworkConfig(mission_gru=mission_gru))
    ids = np.arange(jaxgrid.NUM_MISSIONS)
    table = lambda p: model.apply({"params": p}, ids, groups, method=ActorCritic.mission_table)  # noqa: E731
    w = jax.random.normal(jax.random.key(7), (jaxgrid.NUM_MISSIONS, 128))
    return jax.jit(lambda: (table(params), jax.grad(lambda p: (jnp.tanh(table(p)) * w).sum())(params)))()


@pytest.fixture(scope="module")
def whole_table(net):
    return _table_and_grad(net, 1)  # compiled once for every group count below


@pytest.mark.slow
@pytest.mark.parametrize("groups,mission_gru", [(2, "forest"), (4, "forest"), (1, "scan"), (2, "scan")])
def test_mission_table_in_groups_equals_the_whole(net, whole_table, groups, mission_gru):
    """Splitting the GRU into groups (one per device when sharded) changes nothing but the rounding, and neither does
    running every mission as its own scanned sequence (`mission_gru="scan"`) in place of the prefix forest."""
    (t1, g1), (tg, gg) = whole_table, _table_and_grad(net, groups, mission_gru)
    np.testing.assert_allclose(tg, t1, atol=1e-6)
    for a, b in zip(jax.tree.leaves(gg), jax.tree.leaves(g1)):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)


def test_gru_scan_benchmark_names_a_bad_width_list(capsys):
    from benchmarks import gru_scan

    assert gru_scan.main(["--widths", "8,wide"]) == 2
    assert "--widths takes integers" in capsys.readouterr().err


def older_frames(obs: W.StackedObservation, extra: int, key) -> W.StackedObservation:
    """`obs` with `extra` random, non-zero older frames in front of its own."""
    k_img, k_dir = jax.random.split(key)
    b = obs.image.shape[0]
    image = jax.random.randint(k_img, (b, extra, 7, 7, 3), 0, 11).astype(jnp.uint8)
    direction = jax.nn.one_hot(jax.random.randint(k_dir, (b, extra), 0, 4), 4, dtype=jnp.uint8)
    return obs.replace(image=jnp.concatenate([image, obs.image], 1), direction=jnp.concatenate([direction, obs.direction], 1))


def test_a_unit_view_scale_is_the_pixel_network_rescaled_and_steps_faster_on_colour(obs6):
    pixel_model, params = init_params(jax.random.key(0), TINY_NET)
    unit_model, _ = init_params(jax.random.key(0), dataclasses.replace(TINY_NET, view_scale="unit"))
    rescaled = rescale_view(params, "pixel", "unit")
    logits = lambda m: jax.jit(lambda p, o: m.apply({"params": p}, o, method=ActorCritic.logits))  # noqa: E731
    want = logits(pixel_model)(params, obs6)
    np.testing.assert_allclose(logits(unit_model)(rescaled, obs6), want, rtol=1e-5, atol=1e-5)
    assert np.abs(logits(unit_model)(params, obs6) - want).max() > 1e-2  # the scale is used, not ignored
    assert_same = lambda a, b: chex.assert_trees_all_close(a, b, rtol=1e-6, atol=1e-7)  # noqa: E731
    assert_same(rescale_view(rescaled, "unit", "pixel"), params)
    # the same function, and its kernel gradient is the pixel one x (unit scale / pixel scale) per channel:
    # colour (channel 1 of each frame) 51x, type 25.5x, state 127.5x
    grad = lambda m, p: jax.grad(lambda q: m.apply({"params": q}, obs6, method=ActorCritic.logits).sum())(p)  # noqa: E731
    g_pixel = jax.jit(lambda p: grad(pixel_model, p))(params)["image"]["Conv2x2_0"]["kernel"]
    g_unit = jax.jit(lambda p: grad(unit_model, p))(rescaled)["image"]["Conv2x2_0"]["kernel"]
    np.testing.assert_allclose(g_unit[:, :, 1::3], g_pixel[:, :, 1::3] * 255 / 5, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(g_unit[:, :, 0::3], g_pixel[:, :, 0::3] * 255 / 10, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="view_scale must be one of"):
        NetworkConfig(view_scale="raw")


def test_a_colour_onehot_view_is_the_pixel_network_converted_and_reads_colours_as_categories(obs6):
    pixel_model, params = init_params(jax.random.key(0), TINY_NET)
    onehot_model, fresh = init_params(jax.random.key(0), dataclasses.replace(TINY_NET, view_scale="colour-onehot"))
    assert fresh["image"]["Conv2x2_0"]["kernel"].shape == (2, 2, 4 * 8, 4)  # 4 frames x (type, 6 colours, state)
    encoded = encode_view(obs6.image, "colour-onehot")
    assert encoded.dtype == jnp.uint8 and encoded.shape == obs6.image.shape[:-1] + (8,)
    np.testing.assert_array_equal(encoded[..., 1:7].argmax(-1), obs6.image[..., 1])
    np.testing.assert_array_equal(encoded[..., 1:7].sum(-1), 1)
    np.testing.assert_array_equal(encoded[..., [0, 7]], obs6.image[..., [0, 2]])
    logits = lambda m: jax.jit(lambda p, o: m.apply({"params": p}, o, method=ActorCritic.logits))  # noqa: E731
    want = logits(pixel_model)(params, obs6)
    for via in ("pixel", "unit"):  # exact from either scale
        converted = rescale_view(rescale_view(params, "pixel", via), via, "colour-onehot")
        np.testing.assert_allclose(logits(onehot_model)(converted, obs6), want, rtol=1e-5, atol=1e-5)
    # a colour's weight is free of the others': a network that only sees red (colour 0) in channel 1
    kernel = np.zeros((2, 2, 32, 4), np.float32)
    kernel[:, :, 1::8] = 1.0
    red = dict(fresh, image=dict(fresh["image"], Conv2x2_0=dict(fresh["image"]["Conv2x2_0"], kernel=kernel)))
    hidden = jax.jit(lambda p, x: onehot_model.apply({"params": p}, x, method=lambda m, x: m.image(x)))
    no_red = obs6.image.at[..., 1].set(jnp.where(obs6.image[..., 1] == 0, 1, obs6.image[..., 1]))
    assert np.abs(hidden(red, obs6.image) - hidden(red, no_red)).max() > 0.1
    np.testing.assert_array_equal(hidden(red, no_red), hidden(red, no_red.at[..., 1].set(5)))  # other colours: alike
    with pytest.raises(ValueError, match="cannot be converted"):
        rescale_view(fresh, "colour-onehot", "pixel")


def test_a_widened_frame_stack_acts_as_the_shorter_one_and_can_learn_from_the_older_frames(net, obs6):
    model, params = net
    # (the wide network's mission GRU runs as a scan: the same function, compiled faster)
    wide_model, fresh = init_params(jax.random.key(0), NetworkConfig(frames=8, mission_gru="scan"))
    wide = widen_frames(params, 4, 8)
    chex.assert_trees_all_equal_shapes(wide, fresh)
    obs8 = older_frames(obs6, 4, jax.random.key(3))
    assert obs8.frames == 8 and obs6.frames == 4
    pi, value = jax.jit(lambda p, o: model.apply({"params": p}, o))(params, obs6)  # jitted: eager runs op by op
    pi8, value8 = jax.jit(lambda p, o: wide_model.apply({"params": p}, o))(wide, obs8)
    np.testing.assert_allclose(pi8.logits, pi.logits, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(value8, value, rtol=1e-5, atol=1e-5)
    # the added weights start at zero but get a gradient: training can learn to use the older frames
    grads = jax.jit(jax.grad(lambda p: wide_model.apply({"params": p}, obs8)[1].sum()))(wide)
    assert np.abs(grads["image"]["Conv2x2_0"]["kernel"][:, :, : 4 * 3]).max() > 1e-4
    assert np.abs(grads["direction"]["kernel"][: 4 * 4]).max() > 1e-4
    with pytest.raises(ValueError, match="can only widen"):
        widen_frames(wide, 8, 4)
    with pytest.raises(ValueError, match="not those of a 3-frame network"):
        widen_frames(params, 3, 8)
    with pytest.raises(ValueError, match="frames must be at least 1"):
        NetworkConfig(frames=0)


def test_without_the_pool_the_view_keeps_its_resolution(obs6):
    cfg = NetworkConfig(pool=False)
    assert cfg.image_features == 16 * 64 and NetworkConfig().image_features == 64
    # a checkpoint's config from before the option reads as the paper's pooled network
    old = {k: v for k, v in NetworkConfig().to_dict().items() if k != "pool"}
    assert NetworkConfig.from_dict(old).pool is True
    model, params = init_params(jax.random.key(0), cfg)
    feats = jax.eval_shape(lambda p, o: model.apply({"params": p}, o, method=ActorCritic.features), params, obs6)
    chex.assert_shape(feats, (6, 16 + 16 * 64 + 128))
    image = lambda o: model.apply({"params": params}, o, method=lambda m, o: m.image(o.image))  # noqa: E731
    flat = np.asarray(jax.jit(image)(obs6))
    # the encoder's output equals three XLA convolutions without a pool, relu after each
    x = jnp.transpose(obs6.image, (0, 2, 3, 1, 4)).reshape(6, 7, 7, -1).astype(jnp.float32) / 255.0
    for i in range(3):
        conv = params["image"][f"Conv2x2_{i}"]
        x = jax.lax.conv_general_dilated(x, conv["kernel"], (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        x = jax.nn.relu(x + conv["bias"])
    np.testing.assert_allclose(flat, np.asarray(x.reshape(6, -1)), rtol=1e-4, atol=1e-5)


def test_the_target_channel_marks_the_missions_object_and_is_added_with_zero_weights(net, obs6):
    from jaxgrid.constants import BALL, COLOURS, GOAL, KEY
    from train.network import add_target_channel, mark_target

    # a red ball beside a red key and a blue ball (one colour or one type away), the goal among them
    objects = [("red ball", (3, 2)), ("red key", (4, 2)), ("blue ball", (2, 2)), ("goal", (4, 3))]
    missions = ["go to red ball", "pick up red key", "go to goal", "toggle green box"]
    states = [build_state(n_rooms=1, objects=objects, agent=((3, 4), 3), mission=m) for m in missions]
    obs = jax.vmap(W.stack_first)(jax.jit(jax.vmap(jaxgrid.observe))(jax.tree.map(lambda *xs: np.stack(xs), *states)))
    marked = np.asarray(mark_target(obs.image, obs.mission_id))
    np.testing.assert_array_equal(marked[..., :3], obs.image)
    newest = marked[:, -1]
    for i, (kind, colour) in enumerate([(BALL, COLOURS.index("red")), (KEY, COLOURS.index("red")), (GOAL, None)]):
        want = (newest[i, ..., 0] == kind) & (True if colour is None else newest[i, ..., 1] == colour)
        assert want.sum() == 1, f"{missions[i]}: its object should be in view once"
        np.testing.assert_array_equal(newest[i, ..., 3], want)
    assert not newest[3, ..., 3].any()  # no green box in view

    # added to a trained network, it acts as that network did; the channel's weights start at zero and get a gradient
    model, params = net
    target_model, fresh = init_params(jax.random.key(1), NetworkConfig(target_channel=True, mission_gru="scan"))
    added = add_target_channel(params, 4)
    chex.assert_trees_all_equal_shapes(added, fresh)
    pi, value = jax.jit(lambda p, o: model.apply({"params": p}, o))(params, obs6)
    pi_t, value_t = jax.jit(lambda p, o: target_model.apply({"params": p}, o))(added, obs6)
    np.testing.assert_allclose(pi_t.logits, pi.logits, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(value_t, value, rtol=1e-5, atol=1e-5)
    grads = jax.jit(jax.grad(lambda p: target_model.apply({"params": p}, obs6)[1].sum()))(added)
    assert np.abs(grads["image"]["Conv2x2_0"]["kernel"][:, :, 3::4]).max() > 1e-4

    # the first layer reads the mark at the type channel's largest code, 10 / 255
    cfg = NetworkConfig(pool=False, target_channel=True, mission_gru="scan")
    model, params = init_params(jax.random.key(2), cfg)
    image = jax.jit(lambda p, o: model.apply({"params": p}, o.image, o.mission_id, method=lambda m, i, d: m.image(i, d)))
    x = mark_target(obs6.image, obs6.mission_id).astype(jnp.float32) * jnp.array([1, 1, 1, 10]) / 255.0
    x = jnp.transpose(x, (0, 2, 3, 1, 4)).reshape(6, 7, 7, -1)
    for i in range(3):
        conv = params["image"][f"Conv2x2_{i}"]
        x = jax.lax.conv_general_dilated(x, conv["kernel"], (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        x = jax.nn.relu(x + conv["bias"])
    np.testing.assert_allclose(np.asarray(image(params, obs6)), np.asarray(x.reshape(6, -1)), rtol=1e-4, atol=1e-5)
