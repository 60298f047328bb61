"""Prometheus metrics, in base units, on a registry owned by one app instance."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_LATENCY = (0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter("dbstereo_requests_total", "HTTP requests by route and status",
                                ["route", "status"], registry=r)
        self.request_seconds = Histogram("dbstereo_request_seconds", "Whole request time",
                                         ["route", "model"], buckets=_LATENCY, registry=r)
        self.queue_seconds = Histogram("dbstereo_queue_wait_seconds", "Time from enqueue to batch start",
                                       ["model"], buckets=_LATENCY, registry=r)
        self.inference_seconds = Histogram("dbstereo_inference_seconds", "onnxruntime run time per batch",
                                           ["model"], buckets=_LATENCY, registry=r)
        self.batch_size = Histogram("dbstereo_batch_size", "Pairs per inference batch", ["model"],
                                    buckets=(1, 2, 3, 4, 6, 8, 12, 16, 32), registry=r)
        self.queue_depth = Gauge("dbstereo_queue_depth", "Pairs waiting for inference", ["model"], registry=r)
        self.rejections = Counter("dbstereo_rejections_total", "Requests refused, by reason",
                                  ["reason"], registry=r)
        self.provider = Gauge("dbstereo_provider_info", "1 for each execution provider a model runs on; "
                              "fallback=1 when a requested provider is not in use",
                              ["model", "provider", "fallback"], registry=r)
        # Bounded labels: key names come from the keys file (access.MAX_KEYS), never from requests.
        self.key_requests = Counter("dbstereo_key_requests_total", "Requests by API key name and status",
                                    ["key", "status"], registry=r)
        self.ready = Gauge("dbstereo_ready", "1 when the service reports ready", registry=r)
        self.stream_sessions = Gauge("dbstereo_stream_sessions", "Open /v1/stream sessions", registry=r)
        self.stream_frames = Counter("dbstereo_stream_frames_total", "Stream frames by outcome: received, answered, "
                                     "dropped (a newer frame won), error", ["outcome"], registry=r)
        self.rectify_cache_bytes = Gauge("dbstereo_rectify_cache_bytes",
                                         "Bytes of rectification maps cached, all calibrations together", registry=r)
