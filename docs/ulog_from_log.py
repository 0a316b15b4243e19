"""Writes one PX4 ULog per agent from a simulation's log.json (its measured states and inputs as
PX4 topics, float32, hover thrust 0.55), for docs/plant.md's ULog-against-log.json comparison:

    cnmpc-gen simulate problems/excitation.yaml --plant rotorpy --no-plots --out runs/excite
    python docs/ulog_from_log.py runs/excite/log.json runs/excite/ulog
    cnmpc-gen identify runs/excite/ulog/agent0.ulg runs/excite/ulog/agent1.ulg \\
        --problem problems/excitation.yaml --out runs/excite/model_ulog.yaml

It uses the tests' ULog writer (tests/support/), run from the repository's root.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from support.px4_flight import px4_topics, write_px4  # noqa: E402

HOVER_THRUST = 0.55


def main(log_json: str, out_dir: str) -> None:
    log = json.loads(Path(log_json).read_text())
    # The measured states (the log has none when the plant measures exactly).
    x = np.asarray(log["x_measured"] if log.get("x_measured") is not None else log["x"], float)
    t, u = np.asarray(log["t"], float), np.asarray(log["u"], float)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for agent in range(x.shape[1]):
        topics = px4_topics(
            t, x[:, agent], u[:, agent], hover=HOVER_THRUST, hover_estimate=HOVER_THRUST
        )
        print(write_px4(out / f"agent{agent}.ulg", topics))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
