"""Export downloads over TCP: a download that breaks half way is retried and never leaves a
truncated file under the final name."""

from __future__ import annotations

import pytest

from clients import MapClient, TransportError


def _map_with_big_export(client, state):
    m = client.create_map("big")
    state.export_padding_bytes = 2_000_000
    return m


def test_broken_download_is_retried_from_the_start(live_url, state, tmp_path):
    with MapClient(base_url=live_url, retries=2, backoff_s=0.001) as client:
        m = _map_with_big_export(client, state)
        whole = client.export_map(m.id)
        state.break_export_once = True
        path = client.export_map(m.id, dest=tmp_path / "map.atdnmap")
    assert path.read_bytes() == whole
    assert state.hits["export"] == 3  # the whole one, the broken one, the retry
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.atdnmap"]


def test_broken_download_without_retries_leaves_no_file(live_url, state, tmp_path):
    with MapClient(base_url=live_url, retries=0) as client:
        m = _map_with_big_export(client, state)
        state.break_export_once = True
        with pytest.raises(TransportError):
            client.export_map(m.id, dest=tmp_path / "map.atdnmap")
    assert list(tmp_path.iterdir()) == []
