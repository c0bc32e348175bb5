"""A second MCAP reader, independent of rosbags (which writes the bags and has a reader of its own): the `mcap`
package reads each storage file of a bag directory end to end and mcap-ros2-support decodes every message from
the schema stored in the file itself. A file that is still being written, cut short or not yet moved into place
fails here."""

from __future__ import annotations

from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Footer, Message
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory


def read_mcap_bag(bag: Path) -> dict[str, list[tuple[int, object]]]:
    """{topic: [(log time ns, decoded message)]} of every `*.mcap` file directly in the bag directory."""
    files = sorted(Path(bag).glob("*.mcap"))
    assert files, f"no .mcap file in {bag}: {sorted(p.name for p in Path(bag).iterdir())}"
    out: dict[str, list[tuple[int, object]]] = {}
    for f in files:
        # 1. the whole file as a stream of records, CRCs checked, up to the footer and the closing magic
        records = list(StreamReader(str(f), validate_crcs=True).records)
        assert isinstance(records[-1], Footer), f"{f}: ends with {type(records[-1]).__name__}, not the footer"
        streamed = sum(isinstance(r, Message) for r in records)
        # 2. through the summary and the chunk indexes it points at, every message decoded from its schema
        with open(f, "rb") as fh:
            reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None, f"{f}: no summary section"
            n = 0
            for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
                out.setdefault(channel.topic, []).append((message.log_time, decoded))
                n += 1
        assert n == summary.statistics.message_count, (f, n, summary.statistics.message_count)
        assert streamed == n, (f, streamed, n)  # the stream reader unpacks the chunks: the same messages
    return out
