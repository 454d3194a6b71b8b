import os

# Warp's kernel cache is left where Warp puts it (its user cache, or WARP_CACHE_PATH if
# set): the tests and the command line share one cache, so kernels compile once per
# machine, not once for the tests and again for the first real command.

import pytest
import torch


def pytest_addoption(parser):
    parser.addoption(
        "--run-ptx", action="store_true", default=False,
        help="also run the tests marked ptx (PTX instruction counts, register ceilings of one "
             "Warp / CUDA compiler version); WARP_SDF_RUN_PTX=1 does the same",
    )


def pytest_collection_modifyitems(config, items):
    if config.getoption("--run-ptx") or os.environ.get("WARP_SDF_RUN_PTX", "") not in ("", "0"):
        return
    skip = pytest.mark.skip(reason="compiler-version-specific PTX check: run with --run-ptx")
    for item in items:
        if item.get_closest_marker("ptx") is not None:
            item.add_marker(skip)


def _devices():
    devs = ["cpu"]
    if torch.cuda.is_available():
        devs.append("cuda")
    return devs


DEVICES = _devices()


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param
