"""What a recording holds, as the validator needs it: channel -> schema name."""

from __future__ import annotations

from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from mlrecon.errors import UserError


def recording_channels(path: str | Path) -> dict[str, str]:
    """Channel -> schema name of an MCAP recording, from its summary (or, if it has none, a scan).

    Raises
    ------
    UserError
        If the file is missing or is not a readable MCAP file.
    """
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such recording")
    try:
        with open(p, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is not None and summary.channels:
                return {
                    ch.topic: (summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "")
                    for ch in summary.channels.values()
                }
            out: dict[str, str] = {}
            f.seek(0)
            for schema, channel, _msg in make_reader(f).iter_messages(log_time_order=False):
                out.setdefault(channel.topic, schema.name if schema else "")
            return out
    except (McapError, ValueError, EOFError, OSError) as e:
        raise UserError(f"{p}: not a readable MCAP recording ({type(e).__name__}: {e})") from None
