"""The `imitation` library's side of the .npz round trip (server/tests/cli.rs runs it).

    python imitation_check.py load FILE.npz
        Load FILE with imitation's own `imitation.data.serialize.load` and print its
        trajectories as JSON: obs (final observation included), acts, the number of infos,
        terminal.
    python imitation_check.py write FILE.npz < episodes.json
        Build imitation `Trajectory` objects from JSON episodes ({"obs": [[...]], "acts": [...]},
        obs with the final observation) and write them in imitation's flat .npz layout, as its
        `save` did before it moved to the datasets format: obs, acts, infos, terminal, indices.
"""

import json
import sys
import warnings

import numpy as np
from imitation.data import serialize
from imitation.data.types import Trajectory


def load(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        trajectories = serialize.load(path)
    print(json.dumps([
        {
            "obs": np.asarray(t.obs).tolist(),
            "acts": np.asarray(t.acts).tolist(),
            "infos": None if t.infos is None else len(t.infos),
            "info_types": sorted({type(info).__name__ for info in (t.infos if t.infos is not None else [])}),
            "terminal": bool(t.terminal),
        }
        for t in trajectories
    ]))


def write(path):
    episodes = json.load(sys.stdin)
    trajectories = [
        Trajectory(
            obs=np.array(e["obs"], dtype=np.float64),
            acts=np.array(e["acts"], dtype=np.int64),
            infos=np.array([{} for _ in e["acts"]], dtype=object),
            terminal=False,
        )
        for e in episodes
    ]
    np.savez_compressed(
        path,
        obs=np.concatenate([t.obs for t in trajectories]),
        acts=np.concatenate([t.acts for t in trajectories]),
        infos=np.concatenate([t.infos for t in trajectories]),
        terminal=np.array([t.terminal for t in trajectories]),
        indices=np.cumsum([len(t) for t in trajectories[:-1]]),
    )


if __name__ == "__main__":
    {"load": load, "write": write}[sys.argv[1]](sys.argv[2])
