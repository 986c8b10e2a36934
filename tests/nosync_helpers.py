"""Shared test helpers: refuse every host round trip / allocation, count launches."""

import contextlib

import warp as wp


@contextlib.contextmanager
def _no_host_round_trip():
    """Every way of reading a warp array on the host, synchronising or allocating raises."""

    def refuse(*args, **kwargs):
        raise AssertionError("host round trip or allocation inside a step")

    saved = []
    for owner, name in ((wp.array, "numpy"), (wp.array, "__array__"), (wp.array, "list"),
                        (wp.array, "__init__"), (wp, "synchronize"), (wp, "synchronize_device"),
                        (wp, "synchronize_stream"), (wp, "synchronize_event"), (wp, "zeros"),
                        (wp, "empty"), (wp, "full"), (wp, "clone")):
        saved.append((owner, name, getattr(owner, name)))
        setattr(owner, name, refuse)
    try:
        yield
    finally:
        for owner, name, f in saved:
            setattr(owner, name, f)


@contextlib.contextmanager
def _count_launches(counts):
    orig = wp.launch

    def launch(*args, **kwargs):
        counts[-1] += 1
        return orig(*args, **kwargs)

    wp.launch = launch
    try:
        yield
    finally:
        wp.launch = orig
