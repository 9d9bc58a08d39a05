"""What a recording holds, as the validator needs it: channel -> schema name."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

from mlrecon.errors import UserError

if TYPE_CHECKING:
    from mlrecon.io.mcap_recover import ChannelInfo


def recording_channels(path: str | Path) -> dict[str, str]:
    """Channel -> schema name of an MCAP recording (from its summary, or recovered by a scan of a file that
    lost its summary in a crash).

    Raises
    ------
    UserError
        If the file is missing or is not a readable MCAP file.
    """
    p = Path(path)
    if not p.is_file():
        raise UserError(
            f"{p}: "
            + ("is not a regular file, expected an MCAP recording" if p.exists() else "no such recording")
        )
    return {ch.topic: ch.schema_name for ch in _channel_infos(p)}


def _channel_infos(p: Path) -> list[ChannelInfo]:
    """The channels of recording ``p`` (from its summary or a recovery scan).

    Raises
    ------
    UserError
        If ``p`` is not a readable MCAP file (one sentence naming it).
    """
    from mlrecon.io.mcap_io import open_recording

    try:
        return list(open_recording(p).channels.values())
    except UserError:
        raise
    except (ValueError, EOFError, OSError) as e:
        raise UserError(f"{p}: not a readable MCAP recording ({type(e).__name__}: {e})") from None


@dataclasses.dataclass(frozen=True)
class RecordedChannel:
    """A recording's channel as pass-through needs it: names, encodings and the schema's bytes."""

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    schema_data: bytes | None


def recorded_channels(path: str | Path) -> dict[str, RecordedChannel]:
    """Every channel of a recording with its encodings and, where the summary has it, its schema data.

    Raises
    ------
    UserError
        If the file is missing or is not a readable MCAP file.
    """
    from mcap.reader import make_reader

    p = Path(path)
    infos = _channel_infos(p)
    data: dict[str, bytes] = {}
    try:
        with open(p, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None:
            data = {s.name: s.data for s in summary.schemas.values()}
    except Exception:  # noqa: BLE001 - a damaged summary only costs the foreign schemas' bytes
        data = {}
    return {
        ch.topic: RecordedChannel(
            ch.topic, ch.schema_name, ch.schema_encoding, ch.message_encoding, data.get(ch.schema_name)
        )
        for ch in infos
    }
