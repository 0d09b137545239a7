"""runtime.setup_environment: what it sets reaches jax in a fresh process (subprocesses: the
test process's own jax started long ago)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

# a fresh process: set up the environment, compile one function, report jax's cache settings
# and whether the compile was a persistent-cache hit (jax's monitoring events)
CHILD = textwrap.dedent("""
    import json
    from cfgdp_jax.runtime import setup_environment
    setup_environment()
    import jax, jax.numpy as jnp
    hits = []
    jax.monitoring.register_event_listener(
        lambda event, **kw: hits.append(event) if event == "/jax/compilation_cache/cache_hits" else None)
    jax.jit(lambda x: jnp.sin(x) @ x.T + 3.0)(jnp.ones((8, 8))).block_until_ready()
    print(json.dumps({"dir": jax.config.jax_compilation_cache_dir,
                      "max_size": jax.config.jax_compilation_cache_max_size,
                      "enabled": jax.config.jax_enable_compilation_cache, "hits": len(hits)}))
""")


def _child(env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_compilation_cache_reaches_jax_and_a_second_process_loads_from_it(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    first = _child(env)
    want = tmp_path / "xdg" / "cfgdp_jax" / "xla"
    assert first["dir"] == str(want) and first["enabled"] and first["max_size"] == 4 * 2**30
    assert first["hits"] == 0 and any(p.name.endswith("-cache") for p in want.iterdir())
    assert _child(env)["hits"] >= 1  # the same computations, loaded instead of compiled
    # the user's own values win; the switch turns it off
    own = _child(dict(env, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "own"), JAX_COMPILATION_CACHE_MAX_SIZE="-1"))
    assert own["dir"] == str(tmp_path / "own") and own["max_size"] == -1 and own["hits"] == 0
    off = _child(dict(env, JAX_ENABLE_COMPILATION_CACHE="false"))
    assert not off["enabled"] and off["hits"] == 0
