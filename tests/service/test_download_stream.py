"""A result download that the retention sweep deletes mid-way still sends every byte."""
import asyncio

from service.api.downloads import _open_or_none, _stream


def test_stream_survives_the_file_being_deleted(tmp_path):
    path = tmp_path / "result.glb"
    payload = bytes(range(256)) * 10000  # 2.5 MB: several chunks
    path.write_bytes(payload)
    handle = _open_or_none(path)
    path.unlink()  # what the sweep does
    assert _open_or_none(path) is None

    async def collect():
        return b"".join([chunk async for chunk in _stream(handle)])

    assert asyncio.run(collect()) == payload
    assert handle.closed
