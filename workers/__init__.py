"""Celery workers: thin tasks over the application layer in ``service.jobs``.

Importing this package pins BLAS, OpenMP and numba to one thread per process before numpy
or numba is imported: a 2-core worker host runs two single-threaded job processes.
"""

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
              "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
