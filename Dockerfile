# W2-VLA server image (GPU). PyPI's Linux torch wheels bundle the CUDA runtime; run with `--gpus all`.
#   docker build -t w2vla .
#   docker run --gpus all -v /models:/models w2vla --preset w2vla-4b
# Until the server issue lands, the image's entry point prints the model's parameter table.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/w2vla

# The thin client first (the heavy distribution depends on it), then the model/server distribution.
COPY client/ client/
RUN pip install ./client
COPY pyproject.toml README.md ./
COPY w2vla_core/ w2vla_core/
COPY server/ server/
RUN pip install .

ENTRYPOINT ["python", "-m", "w2vla_core.summary"]
CMD ["--preset", "w2vla-4b"]
