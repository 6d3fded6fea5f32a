"""An agent process loads only what mapping needs: trimesh, scipy and rosbags (``udon_common.lazy``) wait until a
ground-truth mesh, a pose reader or a bag asks for them, and the evaluation's libraries stay out entirely."""

from __future__ import annotations

import json
import subprocess
import sys

# each of these costs an agent 10-65 MB of resident memory; none is needed to map the synthetic room
NOT_AT_START = ("trimesh", "scipy", "rosbags", "networkx", "matplotlib", "skimage", "viser")
PROBE = """
import json, sys
import udon_mesh.cli.agent
at_start = sorted(m for m in {names} if m in sys.modules)
from udon_mesh.data.registry import open_dataset
room = open_dataset("synthetic-room", synthetic_kwargs={{"n_frames": 4, "width": 16, "height": 12, "cache_dir": {cache!r}}})
room[0]
after_a_frame = sorted(m for m in {names} if m in sys.modules)
room.gt_mesh()
after_the_mesh = sorted(m for m in {names} if m in sys.modules)
print(json.dumps([at_start, after_a_frame, after_the_mesh]))
"""


def test_the_agent_imports_no_heavy_library_until_a_dataset_needs_it(tmp_path):
    code = PROBE.format(names=repr(NOT_AT_START), cache=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    at_start, after_a_frame, after_the_mesh = json.loads(out.stdout.splitlines()[-1])
    assert at_start == []
    assert after_a_frame == ["scipy"]  # the synthetic camera path is a scipy PCHIP curve; its frames need no trimesh
    assert "trimesh" in after_the_mesh  # the stand-in does import the library when it is used
