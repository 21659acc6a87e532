"""The shared read loop and frame bookkeeping of services/common/reader.py, with a stand-in service."""

from __future__ import annotations

import logging

import pytest

from services.common import reader
from services.common.reader import FrameBook, PortConfig, read_loop
from services.common.service import Counters


class FakeService:
    """What read_loop and FrameBook use of a ReaderService; stops after ``sleeps`` backoff waits."""

    name, prefix, unit, device = "gps-reader", "d2s2", "unit1", None

    def __init__(self, sleeps: int = 3):
        self.counters = Counters()
        self.port_open = False
        self.port_detail = ""
        self.sleeps_left = sleeps
        self.stopping = False

    def sleep(self, seconds: float) -> bool:
        self.sleeps_left -= 1
        self.stopping = self.sleeps_left <= 0
        return self.stopping


class FakePort:
    opened: list["FakePort"] = []

    def __init__(self, *args, **kwargs):
        self.closed = False
        FakePort.opened.append(self)

    def close(self) -> None:
        self.closed = True


def test_a_port_whose_on_open_fails_is_closed_before_the_retry(monkeypatch):
    FakePort.opened = []
    monkeypatch.setattr(reader.serial, "serial_for_url", FakePort)

    def on_open(port):  # gpsd mode: the ?WATCH write fails
        raise OSError("broken pipe")

    svc = FakeService(sleeps=3)
    read_loop(svc, PortConfig("socket://127.0.0.1:2947", 115200, "gps", raw=False), lambda d, t: None,
              on_open=on_open)
    assert len(FakePort.opened) == 3
    assert all(p.closed for p in FakePort.opened)
    assert svc.counters["open_failures"] == 3


def test_one_failing_frame_loses_only_itself_and_is_logged_once(caplog):
    svc = FakeService()
    book = FrameBook(svc)
    done = []

    def handle(frame):
        if frame % 3 == 1:
            raise OverflowError("can't serialize")
        done.append(frame)

    with caplog.at_level(logging.WARNING, logger="d2s2.reader"):
        book.each(range(6), handle)
        book.each(range(6, 9), handle)
    assert done == [0, 2, 3, 5, 6, 8]
    assert svc.counters["frames_bad"] == 3 and svc.counters["frames_bad_invalid"] == 3
    assert len([r for r in caplog.records if r.exc_info]) == 1


def test_frame_book_adds_only_new_parser_counts():
    svc = FakeService()
    book = FrameBook(svc)
    book.count_bad({"framing": 2})
    book.count_bad({"framing": 2, "checksum": 1})
    book.count_bad({"framing": 5, "checksum": 1})
    assert svc.counters.snapshot() == {"frames_bad": 6, "frames_bad_framing": 5, "frames_bad_checksum": 1}


@pytest.mark.parametrize("url", ["socket://nohost", "socket://h:99999", "socket://h:0", "socket://:80",
                                 "socket://h:abc", "rfc2217://nohost", "rfc2217://h:99999", "rfc2217://h:0",
                                 "rfc2217://h:80?bogus=1", "socket://h:80?bogus=1"])
def test_check_port_rejects_bad_network_urls(url):
    with pytest.raises(reader.ConfigError) as info:
        reader.check_port(url, 115200)
    assert url in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("url", ["socket://127.0.0.1:2947", "socket://[::1]:7000", "rfc2217://host:4000",
                                 "rfc2217://host:4000?timeout=5", "/dev/ttyUSB7", "loop://"])
def test_check_port_accepts_good_urls(url):
    reader.check_port(url, 115200)
