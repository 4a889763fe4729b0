"""What every FuseMap service shares: settings read once, structured logs, a liveliness token,
metrics served as Prometheus text, and a clean shutdown; and the detector workers' base.

Each service holds the liveliness token :func:`proto.keys.alive` and answers
:func:`proto.keys.metrics` (``fusemap/metrics/{service}/{instance}``) with its metrics in the
Prometheus text format, which the API's ``/metrics`` gathers and merges. Logs:
:mod:`fusemap.runtime.logs`; metrics: :mod:`fusemap.runtime.metrics`; settings:
:mod:`fusemap.runtime.settings`.
"""

from __future__ import annotations

import abc
import logging
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

from fusemap.runtime.bus import BusConfig, open_session
from fusemap.runtime.logs import log_event, setup_logging
from fusemap.runtime.metrics import Metrics
from fusemap.runtime.settings import ServiceSettings, SettingsError, load
from fusemap.runtime.wire import frame_from_message
from proto import ErrorReply, FrameMessage, ProtoError, keys


class Service:
    """A running service: its bus session, liveliness token, metrics queryable and stop event.

    Subclasses declare their subscribers and queryables in ``__init__`` through :meth:`declare`,
    which :meth:`close` releases, and then :meth:`announce` themselves; :meth:`run_forever`
    waits for SIGTERM / SIGINT.
    """

    name = "service"
    settings_class: type[ServiceSettings] = ServiceSettings

    def __init__(self, settings: ServiceSettings | None = None, bus: BusConfig | None = None, **overrides):
        """``settings`` (default: from the environment, with ``overrides`` such as
        ``instance="m1"``); ``bus`` replaces the settings' bus configuration (tests)."""
        self.settings = settings if settings is not None else load(self.settings_class, **overrides)
        self.instance = self.settings.instance_id()
        self.log = logging.getLogger(f"fusemap.{self.name}")
        self.metrics = Metrics(self.name, self.instance)
        self.stopped = threading.Event()
        self.session = open_session(bus or self.settings.bus())
        self._declared = []
        self.started_at = time.time()
        self.metrics_key = keys.metrics(self.name, self.instance)
        self._declared.append(self.session.declare_queryable(self.metrics_key, self._serve_metrics))
        self._announced = False

    def announce(self) -> None:
        """Declare the service alive (its liveliness token). Each service calls it last in its
        ``__init__``, once its subscribers and queryables exist, so whoever sees the token can
        use them at once."""
        if not self._announced:
            self._announced = True
            self.declare(self.session.liveliness().declare_token(keys.alive(self.name, self.instance)))

    def declare(self, entity):
        """Keep a declared subscriber / queryable / token alive until :meth:`close`."""
        self._declared.append(entity)
        return entity

    def update_metrics(self) -> None:
        """Set the gauges that are read when the metrics are asked for (queue depths, ...);
        subclasses override it."""

    def _serve_metrics(self, query) -> None:
        self.metrics.set("uptime_seconds", time.time() - self.started_at)
        try:
            self.update_metrics()
        except Exception as e:           # stale gauges are better than no metrics
            log_event(self.log, logging.WARNING, "could not update metrics", error=str(e))
        # reply on our own key: a wildcard query gathers one reply per service instance
        query.reply(self.metrics_key, self.metrics.render().encode())

    def bad_message(self, key: str, error: Exception) -> None:
        """Log and count a message that broke the contract; the service goes on."""
        self.metrics.inc("bad_messages_total", key=key.split("/")[-1])
        log_event(self.log, logging.WARNING, "bad message", key=key, error=str(error))

    def close(self) -> None:
        self.stopped.set()
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:
                pass
        self._declared.clear()
        if not self.session.is_closed():
            self.session.close()

    def run_forever(self) -> None:
        def stop(*_):
            self.stopped.set()
        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
        log_event(self.log, logging.INFO, "started", service=self.name, instance=self.instance)
        try:
            self.stopped.wait()
        finally:
            self.close()


class Worker(Service, abc.ABC):
    """A detector worker: a liveliness token ``fusemap/workers/{kind}/{instance}`` and the
    ``.../infer`` queryable, answered one frame at a time on a worker thread (a long inference
    never blocks the bus's callbacks). Subclasses set ``name`` (the worker kind) and implement
    :meth:`infer`, which turns a decoded Frame into the reply message's bytes. A malformed frame
    or one the model refuses (ValueError) gets an error reply naming the problem; any other
    failure gets an ``internal`` error reply; the worker goes on either way."""

    def __init__(self, settings=None, **kw):
        super().__init__(settings, **kw)
        self.runner = ThreadPoolExecutor(1, thread_name_prefix=f"infer-{self.name}")
        self.declare(self.session.declare_queryable(keys.worker_infer(self.name, self.instance), self._on_query))
        self.declare(self.session.liveliness().declare_token(keys.worker(self.name, self.instance)))
        self.announce()

    @abc.abstractmethod
    def infer(self, job: str, frame) -> tuple[bytes, float]:
        """The reply payload for one frame (a :class:`fusemap.types.Frame`) of ``job`` and the
        seconds the model took."""

    def _on_query(self, query) -> None:
        self.runner.submit(self._answer, query)

    def _answer(self, query) -> None:
        request = query.payload.to_bytes() if query.payload is not None else b""
        self.metrics.inc("request_bytes_total", len(request))
        try:
            message = FrameMessage.decode(request)
        except ProtoError as e:
            self.bad_message(str(query.key_expr), e)
            query.reply_err(ErrorReply(str(e), e.field).encode())
            query.drop()
            return
        try:
            payload, seconds = self.infer(message.job, frame_from_message(message))
            query.reply(query.key_expr, payload)
            self.metrics.inc("reply_bytes_total", len(payload))
            self.metrics.inc("frames_inferred_total")
            self.metrics.observe("frame_stage_seconds", seconds, stage="infer")
        except ValueError as e:          # the model's input checks: bad sizes, dtypes, poses
            self.metrics.inc("bad_frames_total")
            query.reply_err(ErrorReply(str(e), "frame").encode())
        except Exception as e:           # never let one frame stop the worker
            log_event(self.log, logging.ERROR, "inference failed", error=str(e))
            self.metrics.inc("inference_errors_total")
            query.reply_err(ErrorReply(f"inference failed: {e}", "", "internal").encode())
        finally:
            query.drop()

    def close(self) -> None:
        super().close()
        self.runner.shutdown(wait=False, cancel_futures=True)


def run_service(service_class: type[Service]) -> None:
    """A service's entry point: settings from the environment (a bad value ends it with one line
    naming the variable, exit status 2), logs, then serve until SIGTERM / SIGINT."""
    try:
        settings = load(service_class.settings_class)
        setup_logging(settings.log_level)
        service = service_class(settings)
    except SettingsError as e:
        print(f"fusemap {service_class.name}: error: {e}", file=sys.stderr)
        sys.exit(2)
    service.run_forever()
