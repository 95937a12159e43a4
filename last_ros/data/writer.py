"""Writing bags: rosbag2-style folders holding one MCAP file of CDR messages. ROS-free.

`BagWriter` takes serialized (CDR) messages as a ROS subscription delivers them
and writes a folder that `ros2 bag info` and Foxglove open: `metadata.yaml`
beside `<name>_0.mcap`, `ros2msg` schemas with every nested definition, the
offered QoS in each channel's metadata, and statistics. `flush()` closes the
MCAP chunk in progress and pushes it to the OS, so what was flushed survives a
crash of the writer. Reading them is data/bag.py.
"""

from __future__ import annotations

import time
from pathlib import Path

import yaml

from .. import __version__, contract
from .schemas import ros2msg_schema


class BagWriter:
    """Write a rosbag2 bag folder. `topics` maps full topic names to type names."""

    def __init__(self, folder: str | Path, topics: dict[str, str], qos: dict[str, dict] | None = None,
                 compression: str = "zstd", chunk_size: int = 1 << 20):
        from mcap.writer import CompressionType, Writer

        self.folder = Path(folder)
        if self.folder.exists() and any(self.folder.iterdir()):
            raise FileExistsError(f"bag folder {self.folder} exists and is not empty; never overwritten")
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / f"{self.folder.name}_0.mcap"
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=CompressionType[compression.upper()] if compression else CompressionType.NONE)
        self._writer.start(profile="ros2", library=f"last_ros {__version__}")
        self.compression = compression
        self._topics = dict(topics)
        self._qos = {name: (qos or {}).get(name, contract.qos(name.rsplit("/", 1)[-1])) for name in topics}
        self._channel: dict[str, int] = {}
        schema_ids: dict[str, int] = {}
        for name, type_name in topics.items():
            if type_name not in schema_ids:
                text = ros2msg_schema(type_name)
                schema_ids[type_name] = self._writer.register_schema(type_name, "ros2msg", text.encode())
            self._channel[name] = self._writer.register_channel(
                name, "cdr", schema_ids[type_name],
                {"offered_qos_profiles": yaml.safe_dump([self._qos[name]], sort_keys=False)},
            )
        self.counts = {name: 0 for name in topics}
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.closed = False

    def write(self, topic: str, data: bytes, log_time_ns: int | None = None, publish_time_ns: int | None = None):
        t = time.time_ns() if log_time_ns is None else log_time_ns
        self._writer.add_message(self._channel[topic], log_time=t, data=data,
                                 publish_time=t if publish_time_ns is None else publish_time_ns,
                                 sequence=self.counts[topic])
        self.counts[topic] += 1
        self.start_ns = t if self.start_ns is None else min(self.start_ns, t)
        self.end_ns = t if self.end_ns is None else max(self.end_ns, t)

    def flush(self) -> None:
        """End the chunk in progress and hand it to the OS: a crash after this loses none of it."""
        self._writer.flush()

    def abandon(self) -> None:
        """Stop writing after a failed write (a full disk): the file is closed as it stands, without the
        summary that could not be written; what flush() pushed before stays readable."""
        try:
            self._file.close()
        except OSError:  # its last buffered bytes had nowhere to go
            pass
        self.closed = True

    def close(self) -> dict:
        """Finish the MCAP (summary, statistics) and write metadata.yaml. Idempotent."""
        if self.closed:
            return self.metadata
        info = self._metadata()
        self._writer.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(info, sort_keys=False)})
        self._writer.finish()
        self._file.close()
        with open(self.folder / "metadata.yaml", "w") as f:
            yaml.safe_dump({"rosbag2_bagfile_information": info}, f, sort_keys=False)
        self.closed = True
        self.metadata = info
        return info

    def _metadata(self) -> dict:
        start = self.start_ns or 0
        duration = (self.end_ns or 0) - start
        total = sum(self.counts.values())
        return {
            "version": 9,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": total,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": name,
                        "type": type_name,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": [self._qos[name]],
                        "type_description_hash": "",
                    },
                    "message_count": self.counts[name],
                }
                for name, type_name in self._topics.items()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.path.name],
            "files": [{
                "path": self.path.name,
                "starting_time": {"nanoseconds_since_epoch": start},
                "duration": {"nanoseconds": duration},
                "message_count": total,
            }],
            "custom_data": {"writer": "last_ros recorder", "chunk_compression": self.compression or "none"},
            "ros_distro": "jazzy",
        }
