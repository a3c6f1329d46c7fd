"""The one autocast helper every config's ``amp`` goes through, and the one headless pyplot."""

import torch

from drp_models.runtime import device
from drp_models.runtime.figures import pyplot


def test_autocast_follows_enabled_and_the_cpu_switch(monkeypatch):
    with device.autocast("cpu", cpu=True):
        assert torch.is_autocast_enabled("cpu") == device.cpu_bf16_supported()
    # as on a CPU with native bf16 (torch's CPU autocast runs anywhere, only slower)
    monkeypatch.setattr(device, "cpu_bf16_supported", lambda: True)
    with device.autocast("cpu", cpu=True):
        assert torch.is_autocast_enabled("cpu")
        assert torch.get_autocast_dtype("cpu") == torch.bfloat16
    with device.autocast("cpu", cpu=True, enabled=False):
        assert not torch.is_autocast_enabled("cpu")
    with device.autocast("cpu", cpu=False):
        assert not torch.is_autocast_enabled("cpu")


def test_pyplot_draws_headless():
    import matplotlib

    matplotlib.use("svg")  # another backend chosen before: pyplot() still draws on Agg
    plt = pyplot()
    assert plt.get_backend().lower() == "agg"
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    plt.close(fig)
