"""docs/foxglove-layout.json, the layout a user imports into Foxglove to open any run: every topic
and message path it names is one a recording has (the channels are the same in every run), and
its panels are all placed."""

import json
import os
import re

import numpy as np

from services.wire import codec, topics

LAYOUT = os.path.join(os.path.dirname(__file__), "..", "..", "docs", "foxglove-layout.json")


def _strings(x):
    if isinstance(x, dict):
        for k, v in x.items():
            yield k
            yield from _strings(v)
    elif isinstance(x, list):
        for v in x:
            yield from _strings(v)
    elif isinstance(x, str):
        yield x


def _panels(tree):
    if isinstance(tree, str):
        return {tree}
    return _panels(tree["first"]) | _panels(tree["second"])


def test_the_layout_names_only_recorded_topics_and_fields_they_have():
    layout = json.load(open(LAYOUT))
    named = [s for s in _strings(layout["configById"]) if s.startswith("/selfcal/")]
    assert len(named) > 10
    for s in named:
        m = re.fullmatch(r"(/selfcal/[a-z/]+?)(?:\.(\w+)(?:\[(\d+)\])?)?", s)
        assert m, s
        topic = topics.recorded_topic(m.group(1))
        assert topic is not None, f"{s}: not a recorded topic"
        if m.group(2):
            field = topic.message.DESCRIPTOR.fields_by_name.get(m.group(2))
            assert field is not None, f"{s}: {topic.message.__name__} has no field {m.group(2)}"
            assert (m.group(3) is not None) == field.is_repeated, s
    # the point clouds are coloured by fields they carry
    three_d = layout["configById"]["3D!selfcal"]["topics"]
    contacts = [f.name for f in codec.point_cloud(np.zeros((1, 3)), {"residual_mm": [0], "contact": [1],
                                                                     "action": [1]}, 0.0).fields]
    assert three_d["/selfcal/estimator/contacts"]["colorField"] in contacts
    assert three_d["/selfcal/estimator/particles"]["colorField"] in [
        f.name for f in codec.particle_cloud(np.zeros((1, 3)), np.ones(1), 0.0).fields]
    # every panel configured is shown, and only those
    assert _panels(layout["layout"]) == set(layout["configById"])
