FROM python:3.11-slim
WORKDIR /opt/flightmet
COPY pyproject.toml README.md ./
COPY processing processing
COPY service service
COPY workers workers
RUN pip install --no-cache-dir . s3fs
ENV OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1
USER nobody
