# UFG Studio image: Python 3.11, MuJoCo (headless: no GL needed to simulate), the project installed in /app.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    UFG_DATA_DIR=/data UFG_HOST=0.0.0.0

WORKDIR /app
# dependencies first (cached while only the code changes)
COPY pyproject.toml README.md ./
COPY server/__init__.py server/__init__.py
COPY annotation_db/__init__.py annotation_db/__init__.py
RUN pip install -e . && rm -rf /root/.cache
# the code, the bundled assets and the web pages (assets/ is read from the source tree: installed in place);
# .dockerignore keeps the venv, data, caches and git out
COPY . .

RUN useradd --create-home --uid 1000 ufg && mkdir -p /data && chown ufg /data
USER ufg
VOLUME ["/data"]
EXPOSE 8000 8080
CMD ["ufg", "serve", "--host", "0.0.0.0", "--port", "8000", "--viewer-port", "8080"]
