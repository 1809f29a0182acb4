"""world_model.ssim's Gaussian window: the separable blur (rows, then columns; the code's) against the
former 11 x 11 `jax.scipy.signal.convolve2d`, on N random 64 x 64 frames. Prints the device, the mean time
of a call for each and their ratio, and both SSIM values.
  python bench/ssim_blur.py [N]    # default 512
"""
import functools
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from wmdagger_jax.models.world_model import ssim


@functools.partial(jax.jit, static_argnames=("win", "sigma"))
def ssim_conv2d(x, y, win: int = 11, sigma: float = 1.5):
  """The former implementation: the 2-D window as one convolution."""
  w = jnp.asarray([0.299, 0.587, 0.114], x.dtype)
  x = (x @ w).reshape((-1,) + x.shape[-3:-1])
  y = (y @ w).reshape((-1,) + y.shape[-3:-1])
  g = jnp.exp(-0.5 * ((jnp.arange(win) - (win - 1) / 2) / sigma) ** 2)
  k = jnp.outer(g / g.sum(), g / g.sum())
  blur = jax.vmap(lambda im: jax.scipy.signal.convolve2d(im, k, mode="valid"))
  c1, c2 = 0.01 ** 2, 0.03 ** 2
  mx, my = blur(x), blur(y)
  sxx, syy, sxy = blur(x * x) - mx ** 2, blur(y * y) - my ** 2, blur(x * y) - mx * my
  return jnp.mean(((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx ** 2 + my ** 2 + c1) * (sxx + syy + c2)))


def main(n: int) -> None:
  d = jax.devices()[0]
  print(f"device: {d.platform} {d.device_kind}, jax {jax.__version__}; {n} frames of 64 x 64")
  r = np.random.default_rng(0)
  x = jnp.asarray(r.random((n, 64, 64, 3)), jnp.float32)
  y = jnp.clip(x + 0.1 * jnp.asarray(r.standard_normal(x.shape), jnp.float32), 0, 1)
  times = {}
  for name, fn in (("conv2d (former)", ssim_conv2d), ("separable", ssim)):
    value = float(fn(x, y))  # compiles
    t = time.perf_counter()
    for _ in range(5):
      fn(x, y).block_until_ready()
    times[name] = (time.perf_counter() - t) / 5
    print(f"{name}: {times[name] * 1e3:.1f} ms a call, SSIM {value:.7f}")
  print(f"ratio: {times['conv2d (former)'] / times['separable']:.2f}x")


if __name__ == "__main__":
  main(int(sys.argv[1]) if len(sys.argv) > 1 else 512)
