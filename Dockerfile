# UFG Studio image: Python 3.11, MuJoCo (headless: no GL needed to simulate), the project installed in /app.

# The force-closure test's polar search (server/grasp/_polar.c, plain C for ctypes), built where a compiler is: the
# slim image below has none
FROM python:3.11 AS polar
WORKDIR /src
COPY Makefile ./
COPY server/grasp/_polar.c server/grasp/_polar.c
RUN make polar && test -f server/grasp/_polar.so

FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    UFG_DATA_DIR=/data UFG_HOST=0.0.0.0

WORKDIR /app
# pg_dump / pg_restore for `ufg db backup` / `ufg db restore`, of the compose file's PostgreSQL major version (16):
# pg_dump refuses a server newer than itself, and Debian's own client is older (PGDG's repository has the match)
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates postgresql-common \
    && /usr/share/postgresql-common/pgdg/apt.postgresql.org.sh -y \
    && apt-get install -y --no-install-recommends postgresql-client-16 \
    && rm -rf /var/lib/apt/lists/*
# dependencies first (cached while only the code changes)
COPY pyproject.toml README.md ./
COPY server/__init__.py server/__init__.py
COPY annotation_db/__init__.py annotation_db/__init__.py
RUN pip install -e . && rm -rf /root/.cache
# the code, the bundled assets and the web pages (assets/ is read from the source tree: installed in place);
# .dockerignore keeps the venv, data, caches and git out
COPY . .
COPY --from=polar /src/server/grasp/_polar.so server/grasp/_polar.so

RUN useradd --create-home --uid 1000 ufg && mkdir -p /data /backups && chown ufg /data /backups
USER ufg
VOLUME ["/data", "/backups"]
EXPOSE 8000 8080
CMD ["ufg", "serve", "--host", "0.0.0.0", "--port", "8000", "--viewer-port", "8080"]
