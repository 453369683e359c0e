"""What a run will take of the machine, checked before the work starts: a setting that would
exhaust the memory is refused with the numbers and the key to change, instead of a MemoryError
minutes later (or the machine swapping)."""

from __future__ import annotations

__all__ = ["BYTES_PER_PARTICLE", "BYTES_PER_SDF_NODE", "available_memory", "check_memory", "check_sdf_memory"]

# the particle pair (2 x 7 float32), weights, cdf and partial sums, and a row of float32
# log-likelihoods for up to ~64 events of one action
BYTES_PER_PARTICLE = 400


def available_memory(device: str) -> int | None:
    """Bytes that a new allocation can take on the device now, where it can be told."""
    if device == "cpu":
        try:
            with open("/proc/meminfo") as f:
                info = dict(line.split(":", 1) for line in f)
            return int(info["MemAvailable"].split()[0]) * 1024
        except (OSError, KeyError, ValueError):
            return None
    import warp as wp

    return getattr(wp.get_device(device), "free_memory", None)


def check_memory(config, device: str) -> None:
    """Refuse, before any allocation, a particle count the device cannot hold (ValueError with
    the numbers and the key to change)."""
    need, have = config.filter.particles * BYTES_PER_PARTICLE, available_memory(device)
    if have is not None and need > 0.8 * have:
        raise ValueError(f"filter.particles = {config.filter.particles} needs about {need / 2**30:.1f} GiB on {device}, "
                         f"{have / 2**30:.1f} GiB are free: lower filter.particles (--particles)")


# the dense float32 grid the build computes, its host copy, and the int16 quantization before
# the bricks are packed
BYTES_PER_SDF_NODE = 10


def check_sdf_memory(shape, resolution: float, name: str) -> None:
    """Refuse an SDF build whose dense intermediate grid (`shape` nodes) the host cannot hold."""
    nodes = 1
    for n in shape:
        nodes *= int(n)
    need, have = nodes * BYTES_PER_SDF_NODE, available_memory("cpu")
    if have is not None and need > 0.8 * have:
        raise ValueError(f"the SDF of {name} at sdf.resolution = {resolution:g} m has {nodes:.3g} nodes and needs about "
                         f"{need / 2**30:.1f} GiB to build, {have / 2**30:.1f} GiB are free: raise sdf.resolution")
