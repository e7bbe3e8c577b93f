"""The CARE authors' context shipped in bcmdp/data/mtrl: integrity, exactness, and how envs expose it."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml

import bcmdp
from bcmdp import embeddings as E
from bcmdp import mtrl
from bcmdp.context import TaskContexts
from bcmdp.suites import get_suite

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "bcmdp" / "data" / "mtrl"
SOURCE_FILES = (
    "metaworld-mt10.yaml",
    "metaworld-mt50.yaml",
    "roberta_small-metaworld-mt10.json",
    "roberta_small-metaworld-mt50.json",
    "LICENSE",
)


def _source_dir() -> Path | None:
    """The project's copy of the mtrl files (``$BCMDP_MTRL_SOURCE`` or ``shared/mtrl`` beside the
    checkout), when this machine has one."""
    candidates = [
        os.environ.get("BCMDP_MTRL_SOURCE"),
        REPO.parent / "shared/mtrl",
        REPO.parents[1] / "shared/mtrl",
    ]
    return next((Path(c) for c in candidates if c and Path(c, "LICENSE").is_file()), None)


def _json_vectors(name: str) -> dict[str, list[float]]:
    """The vectors of a shipped JSON file, parsed here with json alone (keyed by v1 name)."""
    return json.loads((DATA / name).read_text(encoding="utf-8"))


# ---------------------------------------------------------------------------------- the shipped files


def test_every_shipped_file_matches_its_sha256_in_the_manifest():
    manifest = mtrl.manifest()
    listed = {f["file"]: f["sha256"] for f in manifest["files"]}
    assert set(listed) == set(SOURCE_FILES)
    for name, sha in listed.items():
        assert hashlib.sha256((DATA / name).read_bytes()).hexdigest() == sha, name
    assert manifest["model"] == mtrl.MODEL and manifest["model_name"] == "RoBERTa (mtrl release)"
    assert (manifest["dim"], manifest["pooling"]) == (768, "unknown: not published")
    assert (manifest["normalisation"], manifest["centring"]) == ("none", "none")
    assert "'-v1' by '-v3'" in manifest["name_mapping"]


def test_the_licence_notice_sits_beside_the_files():
    assert (DATA / "LICENSE").read_text().startswith("MIT License")
    notice = (DATA / "NOTICE.md").read_text()
    commit = mtrl.manifest()["source"]["commit"]
    assert commit in notice and "facebookresearch/mtrl" in notice
    for name in SOURCE_FILES[:4]:
        assert f"`{name}`" in notice


def test_shipped_files_are_byte_identical_to_the_project_copy():
    source = _source_dir()
    if source is None:
        pytest.skip("no copy of mtrl's files on this machine (set BCMDP_MTRL_SOURCE to check against one)")
    for name in SOURCE_FILES:
        assert (source / name).read_bytes() == (DATA / name).read_bytes(), name


def test_an_altered_file_is_refused(tmp_path, monkeypatch):
    copy = tmp_path / "mtrl"
    shutil.copytree(DATA, copy)
    vectors = copy / "roberta_small-metaworld-mt50.json"
    vectors.write_text(vectors.read_text().replace("0.0", "0.1", 1))
    monkeypatch.setattr(mtrl, "DATA_DIR", copy)
    for cached in (mtrl.manifest, mtrl._descriptions, mtrl._vectors):
        cached.cache_clear()
    try:
        assert len(mtrl.descriptions()) == 50  # the untouched description file still loads
        with pytest.raises(mtrl.MtrlDataError, match="does not match its sha256"):
            mtrl.vectors()
    finally:
        monkeypatch.undo()
        for cached in (mtrl.manifest, mtrl._descriptions, mtrl._vectors):
            cached.cache_clear()


# --------------------------------------------------------------------------------------- text, vectors


def test_descriptions_are_mtrl_text_verbatim_under_v3_names():
    texts = mtrl.descriptions()
    assert list(texts) == [
        n[:-3] for n in yaml.safe_load((DATA / "metaworld-mt50.yaml").read_text())["description"]
    ]
    assert set(texts) == set(get_suite("MT50").tasks)
    for name in SOURCE_FILES[:2]:  # our strict parser agrees with a YAML parser, and MT10 is a subset
        parsed = yaml.safe_load((DATA / name).read_text())["description"]
        assert mtrl.parse_descriptions((DATA / name).read_text()) == parsed
        assert all(texts[k[:-3]] == v for k, v in parsed.items())
    assert "revolvinig" in texts["door-close"]  # typos are kept (see docs/contexts.md)
    assert texts["disassemble"] == "Pick a nut out of the a peg. Randomize the nut positions."
    assert not texts["plate-slide"].endswith(".")
    assert texts["soccer"].startswith("Kick a soccer into") and "Randomize" not in texts["hand-insert"]


def test_every_vector_equals_its_source_json_value():
    shipped = mtrl.vectors()
    assert list(shipped) == list(mtrl.descriptions())
    for name in ("roberta_small-metaworld-mt50.json", "roberta_small-metaworld-mt10.json"):
        source = _json_vectors(name)
        for v1_name, values in source.items():
            vec = shipped[v1_name[:-3]]
            assert vec.dtype == np.float32 and vec.shape == (768,) and not vec.flags.writeable
            np.testing.assert_array_equal(vec.astype(np.float64), np.asarray(values, dtype=np.float64))
    source = _source_dir()
    if source is not None:  # and, where the project's copy exists, equal to it too
        for v1_name, values in json.loads((source / "roberta_small-metaworld-mt50.json").read_text()).items():
            np.testing.assert_array_equal(shipped[v1_name[:-3]].astype(np.float64), values)


def test_the_mtrl_table_through_the_embeddings_api():
    names = ["door-close", "reach", "window-open"]
    rows = E.embed_tasks(names, model="mtrl-roberta", descriptions="mtrl")
    for name, row in zip(names, rows):
        np.testing.assert_array_equal(row, mtrl.vectors()[name])
    assert E.embedding_dim("mtrl-roberta") == 768
    info = E.model_info("mtrl-roberta")
    assert info["model"] == "mtrl-roberta" and info["embedding_transform"] == "none"
    assert info["vectors_sha256"] == hashlib.sha256((DATA / info["vectors_file"]).read_bytes()).hexdigest()
    json.dumps(info)


def test_mtrl_roberta_needs_mtrl_text():
    with pytest.raises(E.EmbeddingError, match="pass descriptions='mtrl'"):
        E.embed_tasks(["reach"], model="mtrl-roberta")
    with pytest.raises(E.EmbeddingError, match="pass descriptions='mtrl'"):
        gym.make("bcmdp/MT10-v0", embedding_model="mtrl-roberta")
    with pytest.raises(E.EmbeddingError, match="pass descriptions='mtrl'"):
        gym.make("bcmdp/MT10-v0", embedding_model="mtrl-roberta", descriptions={"reach": "Reach it."})


def test_the_toy_has_no_mtrl_text():
    with pytest.raises(ValueError, match="the 50 Meta-World tasks only, not the toy family"):
        gym.make("bcmdp/Toy-v0", descriptions="mtrl")
    with pytest.raises(ValueError, match="not the toy family"):
        gym.make_vec("bcmdp/Toy-ZS-v0", descriptions="mtrl")


def test_unknown_descriptions_source_names_the_closest():
    with pytest.raises(ValueError, match="did you mean 'mtrl'"):
        gym.make("bcmdp/Toy-v0", descriptions="mtlr")
    with pytest.raises(TypeError, match="descriptions must be"):
        gym.make("bcmdp/Toy-v0", descriptions=["a"])


# ------------------------------------------------------------------------------------------- the envs


def test_mt10_with_the_paper_context_serves_the_source_vectors_exactly():
    env = gym.make(
        "bcmdp/MT10-v0", descriptions="mtrl", embedding_model="mtrl-roberta", context=("embedding", "text")
    )
    source = _json_vectors("roberta_small-metaworld-mt10.json")
    space = env.observation_space["embedding"]
    assert space.shape == (768,) and np.isinf(space.high).all()  # unbounded: a component is near 11
    for task in get_suite("MT10").tasks:
        obs, info = env.reset(seed=0, options={"task": task})
        np.testing.assert_array_equal(obs["embedding"].astype(np.float64), source[f"{task}-v1"])
        assert obs["text"] == info["description"] == mtrl.descriptions()[task]
        assert env.observation_space.contains(obs)
    settings = env.unwrapped.settings
    assert (settings["descriptions"], settings["embedding_model"]) == ("mtrl", "mtrl-roberta")
    env.close()


def test_minilm_on_mtrl_text_is_a_table_lookup_without_torch():
    code = (
        "import sys, numpy as np, gymnasium as gym, bcmdp; from bcmdp.embeddings import embed_texts; "
        "from bcmdp import mtrl; "
        "env = gym.make('bcmdp/MT50-v0', descriptions='mtrl'); "
        "obs, info = env.reset(seed=3); "
        "assert obs['embedding'].shape == (384,); "
        "assert info['description'] == mtrl.descriptions()[info['task']]; "
        "np.testing.assert_array_equal(obs['embedding'], embed_texts([info['description']])[0]); "
        "assert 'torch' not in sys.modules, 'computed instead of looked up'"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_centring_subtracts_the_training_tasks_mean_and_is_recorded():
    suite = get_suite("MT10-ZS")
    raw = TaskContexts(suite, descriptions="mtrl", embedding_model="mtrl-roberta")
    centred = TaskContexts(
        suite, descriptions="mtrl", embedding_model="mtrl-roberta", embedding_transform="center"
    )
    source = _json_vectors("roberta_small-metaworld-mt50.json")
    exact = np.array([source[f"{t}-v1"] for t in suite.tasks], dtype=np.float64)
    train = [suite.task_id(t) for t in suite.split("train")]
    expected = (exact - exact[train].mean(axis=0)).astype(np.float32)
    np.testing.assert_array_equal(centred.embeddings, expected)
    np.testing.assert_array_equal(raw.embeddings.astype(np.float64), exact)
    assert centred.embedding_info["embedding_transform"] == "center"
    assert raw.settings()["embedding_sha256"] != centred.settings()["embedding_sha256"]
    # a held-out task is shifted by the same training mean in an env built on either split
    test_env = gym.make(
        "bcmdp/MT10-ZS-v0",
        split="test",
        descriptions="mtrl",
        embedding_model="mtrl-roberta",
        embedding_transform="center",
    )
    obs, info = test_env.reset(seed=0)
    np.testing.assert_array_equal(obs["embedding"], expected[info["task_id"]])
    test_env.close()


def test_bad_transforms_fail_clearly():
    with pytest.raises(ValueError, match="did you mean 'center'"):
        gym.make("bcmdp/Toy-v0", embedding_transform="centre")
    with pytest.raises(ValueError, match="one-task suite"):
        gym.make("bcmdp/MT1-v0", task="reach", embedding_transform="center")


def test_bcmdp_defaults_are_unchanged():
    env = gym.make("bcmdp/MT10-v0")
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(
        obs["embedding"], E.embed_texts([bcmdp.get_task(info["task"]).description])[0]
    )
    space = env.observation_space["embedding"]
    assert (space.low.min(), space.high.max()) == (-1.0, 1.0)
    assert env.unwrapped.settings["descriptions"] == "bcmdp"
    env.close()
