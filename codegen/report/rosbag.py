"""``cnmpc-gen export``: a run's log.json as a ROS 2 bag (rosbag2: MCAP, or sqlite3).

SimLog -> messages (codegen.report.rosbag_messages) -> bag. The bag is written next to its
destination under a temporary name and renamed into place, so a failed export leaves nothing
half-written (and an older bag at the destination untouched). rosbags is the optional extra
``rosbag``, imported only here, when a bag is written.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from codegen.errors import ExportError, MissingExtra
from codegen.report.ros_types import INPUT_MSG, INPUT_TYPE
from codegen.report.rosbag_messages import flight_messages, topics
from codegen.sim.log import LOG_NAME, SimLog

#: Export formats (``--format``).
FORMATS = ("rosbag2",)
#: rosbag2 storage plugins (``--storage``); the first is the default.
STORAGES = ("mcap", "sqlite3")
#: The bag folder written into a run folder when no destination is given.
BAG_NAME = "rosbag2"
#: The ROS 2 distribution whose standard message definitions the bag carries.
ROS_DISTRO = "jazzy"
INSTALL_HINT = "pip install 'cnmpc-gen[rosbag]'"


@dataclass(frozen=True)
class ExportResult:
    """One exported run: where its bag is, how many messages on how many topics."""

    run_dir: Path
    bag: Path
    messages: int
    topics: int
    seconds: float


def check_choice(kind: str, value: str, choices: Sequence[str]) -> None:
    """Raise :class:`ExportError` unless `value` is one of `choices`."""
    if value not in choices:
        raise ExportError(f"unknown {kind} {value!r}: one of {', '.join(choices)}")


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The rosbags typestore of :data:`ROS_DISTRO`'s standard types with the project's
    :data:`INPUT_TYPE` registered. Raises :class:`MissingExtra` without rosbags."""
    try:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError as e:
        raise MissingExtra(
            f"exporting a ROS 2 bag needs the rosbags library: {INSTALL_HINT} ({e})"
        ) from e
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg(INPUT_MSG, INPUT_TYPE))
    return store


def load_run(run_dir: str | Path) -> SimLog:
    """The log of a run folder; :class:`ExportError` naming the folder when it has none or
    the log cannot be read."""
    run = Path(run_dir)
    path = run / LOG_NAME if run.is_dir() else run
    if not path.is_file():
        raise ExportError(
            f"{run_dir}: no {LOG_NAME} (a folder written by cnmpc-gen simulate, or a "
            f"campaign folder with kept logs)"
        )
    try:
        return SimLog.load(path)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ExportError(f"{path}: not a readable flight log: {e}") from e


def write_bag(log: SimLog, out: str | Path, storage: str = "mcap") -> int:
    """Write `log` as the rosbag2 folder `out` (replacing a bag already there); returns the
    number of messages. Atomic: written under a temporary name next to `out`, then renamed."""
    check_choice("storage", storage, STORAGES)
    store = typestore()
    from rosbags.rosbag2 import StoragePlugin, Writer

    dest = Path(out)
    if dest.exists() and not (dest / "metadata.yaml").is_file():
        raise ExportError(f"{dest}: exists and is not a rosbag2 folder; not overwriting it")
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=dest.parent))
    except OSError as e:
        raise ExportError(f"{dest}: cannot write: {e.strerror or e}") from e
    try:
        new = tmp / dest.name
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        count = 0
        with Writer(new, version=9, storage_plugin=plugin) as writer:
            conns = {
                topic: writer.add_connection(topic, msgtype, typestore=store)
                for topic, msgtype in topics(log)
            }
            for topic, msgtype, ns, msg in flight_messages(log, store.types):
                writer.write(conns[topic], ns, store.serialize_cdr(msg, msgtype))
                count += 1
        if dest.exists():
            os.rename(dest, tmp / "replaced")
        os.rename(new, dest)
    except OSError as e:
        raise ExportError(f"{dest}: cannot write: {e.strerror or e}") from e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return count


def export_run(
    run_dir: str | Path,
    out: str | Path | None = None,
    fmt: str = "rosbag2",
    storage: str = "mcap",
) -> ExportResult:
    """Export one run folder's log (`out`: the bag folder, default RUN_DIR/rosbag2)."""
    check_choice("format", fmt, FORMATS)
    check_choice("storage", storage, STORAGES)
    start = time.perf_counter()
    log = load_run(run_dir)
    run = Path(run_dir)
    run = run if run.is_dir() else run.parent
    bag = Path(out) if out is not None else run / BAG_NAME
    count = write_bag(log, bag, storage)
    return ExportResult(run, bag, count, len(topics(log)), time.perf_counter() - start)


def export_runs(
    run_dirs: Sequence[str | Path],
    out: str | Path | None = None,
    fmt: str = "rosbag2",
    storage: str = "mcap",
) -> list[ExportResult]:
    """Export several run folders (e.g. a campaign's kept logs): each into its own
    RUN_DIR/rosbag2, or with `out` into OUT/<run folder name> (one run: OUT itself)."""
    check_choice("format", fmt, FORMATS)
    check_choice("storage", storage, STORAGES)
    for run in run_dirs:  # every folder checked before anything is written
        if not (Path(run) / LOG_NAME).is_file():
            load_run(run)
    if len(run_dirs) == 1:
        return [export_run(run_dirs[0], out, fmt, storage)]
    names = [Path(r).resolve().name for r in run_dirs]
    if out is not None and len(set(names)) < len(names):
        raise ExportError(f"{out}: two runs share a folder name; export them one at a time")
    return [
        export_run(r, None if out is None else Path(out) / n, fmt, storage)
        for r, n in zip(run_dirs, names, strict=True)
    ]
