"""Strict numerics for the whole suite: float64 available, rank promotion raises.

float32 paths are still tested: arrays created as float32 stay float32 under x64.
"""

import os
from pathlib import Path

# XLA's CPU compiler without LLVM's optimisations and with its classic fusion emitters: the
# suite compiles a few hundred programs and runs most of them once on small inputs, so
# compiling is most of its time (~3× less this way). The arithmetic is the same IEEE
# operations (fast-math is off either way); only the speed of the compiled code differs.
os.environ["XLA_FLAGS"] = " ".join(
    [os.environ.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0",
     "--xla_cpu_use_fusion_emitters=false"]).strip()

import jax  # noqa: E402
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# One compilation cache for both xdist workers and every test file (the pipeline's kernels are
# compiled by several of them), inside the checkout; the CLI run in-process uses it too.
os.environ.setdefault("OCTOJAX_JAX_CACHE",
                      str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))
from octojax.io.jax_cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data beside the checkout (read-only real data with known answers)."""
    if not SHARED_DATA.is_dir():
        pytest.fail(f"real test data not found at {SHARED_DATA}; put ../shared beside the clone")
    return SHARED_DATA


@pytest.fixture(autouse=True)
def _strict_numerics():
    """The CLI sets JAX's precision for its command (float32 for tracking); tests that run it
    in-process must not change it for the tests after them."""
    yield
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_numpy_rank_promotion", "raise")


_IMAGE_CHECK = """<script>
window.addEventListener("load", () => {
  const imgs = [...document.images];
  const broken = imgs.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.alt);
  const pre = document.createElement("pre");
  pre.id = "octojax-image-check";
  pre.textContent = JSON.stringify({images: imgs.length, broken: broken});
  document.body.appendChild(pre);
});
</script>"""


@pytest.fixture(scope="session")
def images_in_chromium(tmp_path_factory):
    """``check(html_path) -> {"images": n, "broken": [alt, ...]}``: the page opened in headless
    Chromium (Debian's package), every <img> loaded or not. ``.ci/run`` installs Chromium and
    sets OCTOJAX_REQUIRE_CHROMIUM=1, so CI fails rather than skips without it."""
    import html
    import json
    import os
    import re
    import shutil
    import subprocess

    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("OCTOJAX_REQUIRE_CHROMIUM"):
            pytest.fail("headless Chromium not found; `apt-get install chromium`")
        pytest.skip("headless Chromium is not installed here (`apt-get install chromium`)")
    work = tmp_path_factory.mktemp("chromium")

    def check(page: Path) -> dict:
        copy = page.parent / f"_checked_{page.name}"  # beside the page: same relative links
        copy.write_text(page.read_text(encoding="utf-8").replace("</body>",
                                                                 _IMAGE_CHECK + "</body>"),
                        encoding="utf-8")
        try:
            done = subprocess.run(
                [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync",
                 f"--user-data-dir={work / 'profile'}", "--virtual-time-budget=10000",
                 "--dump-dom", copy.resolve().as_uri()],
                capture_output=True, text=True, timeout=120)
        finally:
            copy.unlink()
        found = re.search(r'<pre id="octojax-image-check">(.*?)</pre>', done.stdout, re.S)
        assert found, f"Chromium did not run the page's check (rc {done.returncode}): " \
                      f"{done.stderr[-2000:]}"
        return json.loads(html.unescape(found.group(1)))

    return check
