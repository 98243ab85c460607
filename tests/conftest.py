"""Shared test helpers."""

import contextlib
import logging

import jax


@contextlib.contextmanager
def compile_log():
    """Collects the messages that JAX logs for each compilation inside the block."""
    messages: list[str] = []

    class _Handler(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            if "Compiling" in msg or "compil" in msg.lower():
                messages.append(msg)

    handler = _Handler(level=logging.DEBUG)
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles(True):
            yield messages
    finally:
        logger.removeHandler(handler)
