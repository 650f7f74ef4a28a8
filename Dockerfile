# One image for both services of docker-compose.yml: `condo serve` and `condo worker`.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN apt-get update && apt-get install -y --no-install-recommends curl libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml ./
COPY shared ./shared
COPY server ./server
COPY client ./client
COPY condo ./condo
COPY migrations ./migrations
COPY bench ./bench
# torch==2.13.0 from the CPU index: the default index resolves to a multi-GB CUDA build
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0 \
    && pip install '.[server]'
ENV CONDO_DATA_DIR=/data OPENBLAS_NUM_THREADS=1
VOLUME /data
EXPOSE 8000
CMD ["condo", "serve", "--host", "0.0.0.0", "--port", "8000"]
