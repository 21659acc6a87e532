"""Shared runtime of every service: bus options, Zenoh sessions, publishers, subscribers, health."""

from .bus import (DEFAULT_CONNECT, ArgumentParser, check_endpoint, DEFAULT_PREFIX, DEFAULT_UNIT, BusConfig, ConfigError, add_bus_arguments,
                  bus_config_from_args, open_session, open_session_within, zenoh_config)
from .service import Counters, Publisher, Received, RunError, Service, Subscriber, cli, stop_on_signals

__all__ = ["DEFAULT_CONNECT", "ArgumentParser", "check_endpoint", "DEFAULT_PREFIX", "DEFAULT_UNIT", "BusConfig", "ConfigError", "add_bus_arguments",
           "bus_config_from_args", "open_session", "open_session_within", "zenoh_config", "Counters", "Publisher", "Received",
           "RunError", "Service", "Subscriber", "cli", "stop_on_signals"]
