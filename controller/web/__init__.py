"""The operator's window: the daemon's live page, the ``/api/v1`` JSON API, ``/healthz`` and
``/metrics``, served in the daemon's own asyncio loop (or from a store by ``evdispatch web``).

Modules: :mod:`.state` builds the JSON documents (pure, from a view of the daemon or of a
store), :mod:`.hub` keeps the live view and the per-tab stream queues, :mod:`.app` is the
Starlette application, :mod:`.server` runs uvicorn without its signal handlers,
:mod:`.overrides` holds the operator's time-limited set-points, :mod:`.schemas` the JSON
Schema of every response, :mod:`.metrics` the Prometheus text.

Needs the ``[web]`` extra (Starlette, uvicorn, prometheus_client); the daemon runs without it
and says so.
"""
