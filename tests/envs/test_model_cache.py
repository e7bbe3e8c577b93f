"""The compiled-model cache: same model and trajectories as the XML, invalidated by any input, self-healing.

Every test points ``BCMDP_CACHE_DIR`` at a temporary folder; none touches the user's cache.
"""

from __future__ import annotations

import json
import struct
import threading
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from metaworld.env_dict import ALL_V3_ENVIRONMENTS

from bcmdp.envs import common as vector_common
from bcmdp.envs import metaworld as metaworld_env
from bcmdp.envs import model_cache
from bcmdp.envs.metaworld import MetaWorldBCMDP, build_sim
from bcmdp.envs.model_cache import cache_folder, load_model, model_key
from bcmdp.io import cache_root


@pytest.fixture(autouse=True)
def private_cache(tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv("BCMDP_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)  # MuJoCo logs warnings about damaged files to ./MUJOCO_LOG.TXT
    return tmp_path / "cache"


def _bytes(model: mujoco.MjModel) -> bytes:
    buffer = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer.tobytes()


def _entries() -> list[Path]:
    return sorted(cache_folder().glob("*.mjb"))


def test_cache_root_honours_bcmdp_then_xdg_then_home(monkeypatch, tmp_path):
    assert cache_root() == tmp_path / "cache"
    monkeypatch.delenv("BCMDP_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "bcmdp"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache_root() == Path("~/.cache/bcmdp").expanduser()


@pytest.mark.parametrize("env_name", ["pick-place-v3", "door-open-v3"])
def test_cached_sim_model_is_metaworlds_model_cold_and_warm(env_name):
    env_cls = ALL_V3_ENVIRONMENTS[env_name]
    kwargs = {"render_mode": "rgb_array", "width": 640, "height": 720}
    reference = _bytes(env_cls(**kwargs).model)  # Meta-World's own construction
    cold = build_sim(env_cls, **kwargs)
    assert len(_entries()) == 1
    warm = build_sim(env_cls, **kwargs)
    assert _bytes(cold.model) == reference
    assert _bytes(warm.model) == reference


# What dropping the textures changes in a compiled model: the textures, the materials' references to
# them, the name table's layout (texture names are gone from it) and so the model's size.
_TEXTURE_FIELDS = {"ntex", "ntexdata", "nnames", "nnames_map", "npaths", "nbuffer"}
_TEXTURE_ARRAYS = ("tex_", "mat_texid", "name_", "names", "paths")


def _fields(model: mujoco.MjModel) -> dict[str, object]:
    out: dict[str, object] = {}
    for name in dir(model):
        if name.startswith("_"):
            continue
        try:
            value = getattr(model, name)
        except Exception:  # noqa: BLE001  (properties MuJoCo refuses to read on this model)
            continue
        if isinstance(value, (int, float, np.ndarray)):
            out[name] = np.array(value, copy=True)
    for group in ("opt", "vis", "stat"):  # the option, visual and statistic structs, field by field
        struct_ = getattr(model, group)
        for name in dir(struct_):
            value = getattr(struct_, name)
            if not name.startswith("_") and isinstance(value, (int, float, np.ndarray)):
                out[f"{group}.{name}"] = np.array(value, copy=True)
    return out


@pytest.mark.parametrize("env_name", ["pick-place-v3", "assembly-v3", "stick-pull-v3"])
def test_model_without_textures_differs_only_in_its_textures(env_name):
    """Every number of the untextured model but the textures' own is the textured model's."""
    xml = ALL_V3_ENVIRONMENTS[env_name]().model_name
    textured = mujoco.MjModel.from_xml_path(xml)
    bare = load_model(xml, textures=False)
    assert textured.ntex > 0 and bare.ntex == 0 and bare.ntexdata == 0
    assert (bare.mat_texid == -1).all()
    assert mujoco.mj_sizeModel(bare) < 0.8 * mujoco.mj_sizeModel(textured)
    full, stripped = _fields(textured), _fields(bare)
    assert full.keys() == stripped.keys()
    kept = [n for n in full if n not in _TEXTURE_FIELDS and not n.startswith(_TEXTURE_ARRAYS)]
    assert len(kept) > 300  # most of the model is compared
    # Compared bit for bit (stick-pull's meshes have a degenerate polygon whose normal is NaN in both).
    different = [
        n for n in kept if full[n].shape != stripped[n].shape or full[n].tobytes() != stripped[n].tobytes()
    ]
    assert different == []
    for kind, count in [
        (mujoco.mjtObj.mjOBJ_BODY, textured.nbody),
        (mujoco.mjtObj.mjOBJ_SITE, textured.nsite),
    ]:
        names = [mujoco.mj_id2name(textured, kind, i) for i in range(count)]
        assert [mujoco.mj_id2name(bare, kind, i) for i in range(count)] == names
        named = [(i, name) for i, name in enumerate(names) if name]  # the name table still finds them
        assert named and all(mujoco.mj_name2id(bare, kind, name) == i for i, name in named)


def test_sims_that_do_not_render_load_untextured_models_with_the_same_trajectories():
    """A simulator without a render mode gets the untextured model; its trajectories are, bit for bit,
    those of the textured model Meta-World builds for a rendering one."""
    actions = np.random.default_rng(2).uniform(-1, 1, (150, 4)).astype(np.float32)
    rendering = MetaWorldBCMDP(suite="MT10", render_mode="rgb_array")
    plain = MetaWorldBCMDP(suite="MT10")
    textured, untextured = _rollout(rendering, actions), _rollout(plain, actions)
    assert rendering._sims["pick-place"].model.ntex > 0
    assert plain._sims["pick-place"].model.ntex == 0
    assert len(_entries()) == 2  # one entry per variant
    assert untextured == textured
    assert _rollout(MetaWorldBCMDP(suite="MT10"), actions) == textured  # warm: from the entry


def _rollout(env: MetaWorldBCMDP, actions: np.ndarray) -> list[bytes]:
    obs, _ = env.reset(seed=3, options={"task": "pick-place", "variation": 5})
    out = [obs["observation"].tobytes()]
    for action in actions:
        obs, reward, *_ = env.step(action)
        out += [obs["observation"].tobytes(), struct.pack("d", reward)]
    return out


def test_trajectories_from_cached_model_equal_those_from_xml():
    actions = np.random.default_rng(0).uniform(-1, 1, (150, 4)).astype(np.float32)
    compiled = _rollout(MetaWorldBCMDP(suite="MT10"), actions)  # cold: compiled from the XML
    assert len(_entries()) == 1
    cached = _rollout(MetaWorldBCMDP(suite="MT10"), actions)  # warm: loaded from the .mjb
    assert cached == compiled


def _damage_truncate(entry: Path) -> None:
    entry.write_bytes(entry.read_bytes()[:1000])


def _damage_flip_a_byte(entry: Path) -> None:
    data = bytearray(entry.read_bytes())
    data[len(data) // 2] ^= 0xFF
    entry.write_bytes(bytes(data))


def _damage_garbage_same_size(entry: Path) -> None:
    size = entry.stat().st_size
    entry.write_bytes(b"\0" * size)
    sidecar = entry.with_suffix(".json")
    record = json.loads(sidecar.read_text())
    record["crc32"] = zlib.crc32(b"\0" * size)
    sidecar.write_text(json.dumps(record))


def _damage_sidecar(entry: Path) -> None:
    entry.with_suffix(".json").write_text("{not json")


def _remove_sidecar(entry: Path) -> None:
    entry.with_suffix(".json").unlink()


@pytest.mark.parametrize(
    "damage",
    [_damage_truncate, _damage_flip_a_byte, _damage_garbage_same_size, _damage_sidecar, _remove_sidecar],
)
def test_corrupt_entry_is_rebuilt_not_an_error(damage):
    xml = ALL_V3_ENVIRONMENTS["reach-v3"]().model_name
    reference = _bytes(mujoco.MjModel.from_xml_path(xml))
    load_model(xml)
    (entry,) = _entries()
    damage(entry)
    assert _bytes(load_model(xml)) == reference
    assert model_cache._read_entry(entry) is not None  # rewritten, valid again
    assert _bytes(model_cache._read_entry(entry)) == reference


def _write_model(folder: Path, include_body: str, mesh_scale: float) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    triangles = [((0, 0, 0), (1, 0, 0), (0, 1, 0)), ((0, 0, 0), (0, 1, 0), (0, 0, 1)),
                 ((0, 0, 0), (0, 0, 1), (1, 0, 0)), ((1, 0, 0), (0, 0, 1), (0, 1, 0))]  # fmt: skip
    stl = bytearray(80) + struct.pack("<I", len(triangles))
    for triangle in triangles:
        stl += struct.pack("<3f", 0, 0, 0)
        for vertex in triangle:
            stl += struct.pack("<3f", *(mesh_scale * c for c in vertex))
        stl += b"\0\0"
    (folder / "meshes").mkdir(exist_ok=True)
    (folder / "meshes" / "tet.stl").write_bytes(bytes(stl))
    (folder / "part.xml").write_text(f"<mujocoinclude>{include_body}</mujocoinclude>")
    model = folder / "model.xml"
    model.write_text(
        '<mujoco><compiler meshdir="meshes"/><asset><mesh name="tet" file="tet.stl"/></asset>'
        '<worldbody><include file="part.xml"/><body pos="0 0 1"><freejoint/>'
        '<geom type="mesh" mesh="tet"/></body></worldbody></mujoco>'
    )
    return model


def test_key_changes_with_the_xml_its_includes_its_assets_and_mujoco(tmp_path, monkeypatch):
    box = '<geom type="box" size="1 1 0.1"/>'
    model = _write_model(tmp_path / "m", box, 0.1)
    base = model_key(model)
    assert model_key(model) == base
    assert model_key(_write_model(tmp_path / "copy", box, 0.1)) == base  # content, not location
    assert model_key(_write_model(tmp_path / "inc", '<geom type="box" size="1 1 0.2"/>', 0.1)) != base
    assert model_key(_write_model(tmp_path / "mesh", box, 0.2)) != base
    edited = _write_model(tmp_path / "xml", box, 0.1)
    edited.write_text(edited.read_text().replace('pos="0 0 1"', 'pos="0 0 2"'))
    assert model_key(edited) != base
    monkeypatch.setattr(mujoco, "__version__", "0.0.0")
    assert model_key(model) != base


def test_stale_inputs_select_a_new_entry_and_both_load(tmp_path):
    model = _write_model(tmp_path / "m", '<geom type="box" size="1 1 0.1"/>', 0.1)
    first = _bytes(load_model(model))
    _write_model(tmp_path / "m", '<geom type="box" size="1 1 0.3"/>', 0.1)
    second = _bytes(load_model(model))
    assert first != second
    assert second == _bytes(mujoco.MjModel.from_xml_path(str(model)))
    assert len(_entries()) == 2


def test_unwritable_cache_warns_and_still_loads(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("BCMDP_CACHE_DIR", str(blocker))
    model = _write_model(tmp_path / "m", '<geom type="box" size="1 1 0.1"/>', 0.1)
    with pytest.warns(UserWarning, match="BCMDP_CACHE_DIR"):
        loaded = load_model(model)
    assert _bytes(loaded) == _bytes(mujoco.MjModel.from_xml_path(str(model)))


def test_cache_can_be_turned_off(monkeypatch):
    monkeypatch.setenv("BCMDP_MODEL_CACHE", "0")
    xml = ALL_V3_ENVIRONMENTS["reach-v3"]().model_name
    assert _bytes(load_model(xml)) == _bytes(mujoco.MjModel.from_xml_path(xml))
    assert not _entries()


def test_threads_asking_for_one_model_compile_it_once(monkeypatch):
    """Two sub-envs of one XML (coffee-button and coffee-pull) built at once: the second waits for the
    first's entry instead of compiling the same model again."""
    writes = []
    write_entry = model_cache._write_entry
    monkeypatch.setattr(model_cache, "_write_entry", lambda *a: (writes.append(a[0]), write_entry(*a)))
    xml = ALL_V3_ENVIRONMENTS["coffee-button-v3"]().model_name
    assert xml == ALL_V3_ENVIRONMENTS["coffee-pull-v3"]().model_name
    start = threading.Barrier(2)

    def load(_: int) -> bytes:
        start.wait()
        return _bytes(load_model(xml))

    with ThreadPoolExecutor(2) as pool:
        first, second = pool.map(load, range(2))
    assert len(writes) == 1 and len(_entries()) == 1
    assert first == second == _bytes(mujoco.MjModel.from_xml_path(xml))


def _vector_rollout(actions: np.ndarray) -> tuple[list[bytes], set[str]]:
    builders: set[str] = set()
    build = metaworld_env.load_model

    def recording_load(path, **kwargs):
        builders.add(threading.current_thread().name.split("_")[0])
        return build(path, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(metaworld_env, "load_model", recording_load)
        envs = gym.make_vec("bcmdp/MT10-v0", goals="fixed")
        obs, _ = envs.reset(seed=4)
    out = [obs["observation"].tobytes()]
    for action in actions:
        obs, reward, *_ = envs.step(action)
        out += [obs["observation"].tobytes(), reward.tobytes()]
    envs.close()
    return out, builders


@pytest.mark.parametrize("cache", ["cold", "warm", "off"])
def test_threaded_first_build_gives_the_one_by_one_trajectories(cache, monkeypatch):
    """The sync vector env builds its sub-envs' simulators in a thread per core before the first reset;
    the trajectories are those of building them one by one in this thread."""
    if cache == "off":
        monkeypatch.setenv("BCMDP_MODEL_CACHE", "0")
    actions = np.random.default_rng(1).uniform(-1, 1, (40, 10, 4)).astype(np.float32)
    monkeypatch.setattr(vector_common, "usable_cores", lambda: 1)
    one_by_one, builders = _vector_rollout(actions)
    assert builders == {"MainThread"}
    if cache == "cold":
        for entry in _entries():  # the threaded build then compiles every model again
            entry.unlink()
    monkeypatch.setattr(vector_common, "usable_cores", lambda: 2)
    threaded, builders = _vector_rollout(actions)
    assert builders == {"bcmdp-build"}
    assert threaded == one_by_one


def test_threaded_build_queues_each_model_once_before_its_repeats():
    """MT50's 50 tasks use 36 models: the threaded build starts one sub-env per model first, so a
    thread never waits for another's compile of the same model, and the repeats load it from the cache."""
    envs = gym.make_vec("bcmdp/MT50-v0")
    subs = [env.unwrapped for env in envs.envs]
    order = vector_common.build_order(subs)
    models = [sub.simulator_models()[0] for sub in order]
    assert sorted(map(id, order)) == sorted(map(id, subs))
    assert len(set(models)) == 36
    assert len(set(models[:36])) == 36 and set(models[36:]) <= set(models[:36])
    coffee = [sub.tasks[0] for sub in order if "coffee" in sub.tasks[0]]
    assert coffee == ["coffee-button", "coffee-pull", "coffee-push"]  # the suite's order within a group
    assert [sub.tasks[0] for sub in order].index("coffee-pull") >= 36
    for sub in subs[8:10]:  # the paths are those the simulators load
        sub.build_simulators()
        assert [sim.fullpath for sim in sub._sims.values()] == sub.simulator_models()
    envs.close()
