"""Shared test helpers."""

import contextlib
import logging

import jax
import pytest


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


@pytest.fixture(scope="session")
def resnet_weights(tmp_path_factory):
    """A randomly initialised torchvision resnet18 (batch-norm statistics made non-trivial),
    saved as a .pth and converted by the project's converter."""
    import torch

    from experiments import convert_resnet
    from tests.torch_cpu import import_torchvision

    tv = import_torchvision()
    torch.manual_seed(0)
    net = tv.models.resnet18()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    d = tmp_path_factory.mktemp("resnet")
    torch.save(net.state_dict(), d / "resnet18.pth")
    assert convert_resnet.main([str(d / "resnet18.pth"), str(d / "resnet18.safetensors")]) == 0
    return net.eval(), d / "resnet18.safetensors"
