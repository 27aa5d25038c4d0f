"""Build hook for the optional compiled kernels; all metadata lives in pyproject.toml.

``teamd._fastcore`` is optional: without a C compiler the build skips it and
:mod:`teamd.fastcore` falls back to the pure-Python/numpy paths, which give identical results.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "teamd._fastcore",
            ["teamd/_fastcore.c"],
            optional=True,
            extra_compile_args=["-O2"],
        )
    ]
)
