"""glibc malloc settings for batch processes: keep freed memory for the next use."""

import ctypes

# Blocks of up to this many bytes come from the heap, not from a fresh mmap each, and up to
# TRIM_THRESHOLD bytes of free heap top are kept rather than returned to the system (bytes;
# glibc's mallopt M_MMAP_THRESHOLD, at most 32 MiB on 64 bits, and M_TRIM_THRESHOLD).
MMAP_THRESHOLD = 32 << 20
TRIM_THRESHOLD = 128 << 20


def keep_freed_memory(mmap_threshold=MMAP_THRESHOLD, trim=TRIM_THRESHOLD):
    """Make glibc's malloc keep this process's freed memory for its next use.

    A batch process (the ``estimator`` command, a pool worker) allocates and frees the same
    arrays over and over (a chunk's messages, its decoded samples, the estimates; a task's bag
    and scores). With glibc's defaults the large ones are fresh mmaps and the heap's free top
    is returned to the system, so their pages are faulted in again each time: measured here
    2100-3000 minor faults per 55-ms ``estimator evaluate`` task in a forked worker, and in
    a replay of ``bags/auv_waves`` 6050 faults in a fresh process and 3450 in the next
    replay of the same process (8-10 ms of system time). With these thresholds: 3990, then
    about 10. Fixed thresholds also stop glibc's dynamic adjustment. Nothing happens where
    the C library is not glibc. The node does not call it (its allocations are per message
    and small).

    :param mmap_threshold: bytes; blocks up to this size come from the heap.
    :param trim: bytes of free heap top kept.
    :returns: True when both settings were taken.
    """
    try:
        libc = ctypes.CDLL('libc.so.6')
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    return bool(mallopt(m_mmap_threshold, int(mmap_threshold))) and \
        bool(mallopt(m_trim_threshold, int(trim)))
