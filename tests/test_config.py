"""StreamingConfig: the option records of each stage, composed; the flat keyword form built on
them; the static settings derived with no defaults of their own."""

from __future__ import annotations

import dataclasses
import pickle
import typing

import pytest

import jaxstream as js
from jaxstream.config import GROUPS, StreamingConfig, option_group
from jaxstream.host.plan import TaskOptions
from jaxstream.lod import build_lod
from jaxstream.lod import procedural as P
from jaxstream.runtime.policies import LoadPolicy
from jaxstream.runtime.streaming import RequestOptions, StreamingStatic, scene_tables


def literal_options():
    """(group, option, allowed values) of every option typed as a Literal."""
    for group, cls in GROUPS.items():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if typing.get_origin(hints[f.name]) is typing.Literal:
                yield group, f.name, typing.get_args(hints[f.name])


def test_flat_and_grouped_forms_are_one_configuration():
    flat = StreamingConfig(latency_frames=3, load_order="error", max_loads=64)
    grouped = StreamingConfig(
        tasks=TaskOptions(latency_frames=3), loading=LoadPolicy(load_order="error"),
        requests=RequestOptions(max_loads=64),
    )  # fmt: skip
    assert flat == grouped and hash(flat) == hash(grouped)
    assert flat.latency_frames == 3 and flat.tasks.latency_frames == 3
    # A group and flat options of the same group: the options change the given group.
    mixed = StreamingConfig(tasks=TaskOptions(latency_frames=3), async_transfer=True)
    assert mixed.latency_frames == 3 and mixed.async_transfer
    assert flat.replace(max_loads=8).max_loads == 8 and flat.replace(max_loads=8).latency_frames == 3
    assert flat.replace(tasks=TaskOptions()).latency_frames == 2
    assert pickle.loads(pickle.dumps(flat)) == flat


def test_every_option_is_in_exactly_one_group_and_reads_back_flat():
    c = StreamingConfig()
    opts = c.options()
    names = [f.name for cls in GROUPS.values() for f in dataclasses.fields(cls)]
    assert len(names) == len(set(names))  # no option name in two groups
    assert set(opts) == set(names) | {"runtime"}
    for name in names:
        group = option_group(name)
        assert getattr(c, name) == getattr(getattr(c, group), name), name
    with pytest.raises(TypeError, match="unknown option 'bogus'"):
        StreamingConfig(bogus=1)
    with pytest.raises(AttributeError):
        c.bogus  # noqa: B018
    with pytest.raises(ValueError, match="tasks must be a TaskOptions"):
        StreamingConfig(tasks=LoadPolicy())


def test_each_choice_is_declared_once_and_checked_by_its_stage():
    """Every Literal-typed option takes each of its values and refuses any other, naming
    itself; the record refuses it too (the check lives with the stage)."""
    cases = list(literal_options())
    assert {n for _, n, _ in cases} >= {"task_model", "request_order", "storage_model", "cluster_ids", "load_order",
                                        "unload_order", "clas_scheme", "persistent", "adaptive_timing"}  # fmt: skip
    for group, name, allowed in cases:
        for value in allowed:
            kw = {name: value}
            if name == "task_model" and value == "queue":
                kw["latency_frames"] = 4  # a latency only the queue takes
            assert getattr(StreamingConfig(**kw), name) == value
        with pytest.raises(ValueError, match=rf"StreamingConfig: {name} must be one of"):
            StreamingConfig(**{name: "no-such-value"})
        with pytest.raises(ValueError, match=rf"{name} must be one of"):
            GROUPS[group](**{name: "no-such-value"})


def test_static_settings_have_no_defaults_of_their_own():
    """The trap of two default sets: StreamingStatic has none, so every field comes from
    `StreamingConfig.static`; the defaults' static form carries the config's rules."""
    for f in dataclasses.fields(StreamingStatic):
        assert f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING, f.name
    scene = js.Scene.grid(build_lod(*P.demo_mesh(300)), 2, unique=True)
    c = StreamingConfig()
    static = c.static(scene_tables(scene, to_device=False, config=c))
    for name in ("task_model", "request_order", "storage_model", "cluster_ids", "load_order", "unload_order",
                 "adaptive_timing"):  # fmt: skip
        assert getattr(static, name) == getattr(c, name), name

