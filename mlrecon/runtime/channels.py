"""What a recording holds, as the validator needs it: channel -> schema name."""

from __future__ import annotations

from pathlib import Path

from mlrecon.errors import UserError


def recording_channels(path: str | Path) -> dict[str, str]:
    """Channel -> schema name of an MCAP recording (from its summary, or recovered by a scan of a file that
    lost its summary in a crash).

    Raises
    ------
    UserError
        If the file is missing or is not a readable MCAP file.
    """
    from mlrecon.io.mcap_io import open_recording

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such recording")
    try:
        src = open_recording(p)
        return {ch.topic: ch.schema_name for ch in src.channels.values()}
    except UserError:
        raise
    except (ValueError, EOFError, OSError) as e:
        raise UserError(f"{p}: not a readable MCAP recording ({type(e).__name__}: {e})") from None
