import platform

import pytest

from cnos_runtime.memory import fix_mmap_threshold


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_mmap_threshold_is_set_on_glibc():
    assert fix_mmap_threshold() is True
    assert fix_mmap_threshold.cache_info().currsize == 1  # once per process
