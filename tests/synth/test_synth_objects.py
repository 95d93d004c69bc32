"""`sgtool synth` writes the room's ground-truth objects.json (schema of sgtool.objects)."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from sgtool.objects.schema import read_objects_json
from sgtool.synth.scene import CLASS_ID, build_room


def test_objects_json_lists_the_rooms_instances(synth_scene):
    objs, meta = read_objects_json(synth_scene / "objects.json")
    assert meta["source"] == "synth" and meta["structure_classes"] == ["wall", "floor", "ceiling"]
    counts = Counter(o.class_name for o in objs)
    assert counts == {
        "bed": 1, "sofa": 1, "table": 1, "chair": 2, "shelf": 1, "cabinet": 1,
        "lamp": 1, "picture": 5, "door": 1, "rug": 1,
    }  # fmt: skip
    assert [o.id for o in objs] == list(range(15))
    room = build_room(3)
    for o in objs:
        assert o.class_id == CLASS_ID[o.class_name]
        assert np.all(o.aabb.min >= -1e-6) and np.all(o.aabb.max <= room.size + 1e-6)
        assert np.all(o.centroid >= o.aabb.min - 1e-6) and np.all(o.centroid <= o.aabb.max + 1e-6)
        # the minimum-area OBB is never bigger than the AABB (equal for the box-made ones)
        v_obb, v_aabb = np.prod(o.obb.extent), np.prod(o.aabb.max - o.aabb.min)
        assert v_obb <= v_aabb * (1 + 1e-4)
        if o.class_name != "lamp":
            assert v_obb == pytest.approx(v_aabb, rel=1e-4)
    chairs = [o for o in objs if o.class_name == "chair"]
    np.testing.assert_allclose(
        chairs[0].aabb.max - chairs[0].aabb.min, [0.42, 0.42, 0.9], atol=2e-6
    )
    rug = next(o for o in objs if o.class_name == "rug")
    np.testing.assert_allclose(rug.aabb.max - rug.aabb.min, [2.0, 1.4, 0.01], atol=2e-6)
