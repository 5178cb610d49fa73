# MPC Lab in a container: a build stage makes the wheel, the runtime stage installs it
# (non-editable, dependencies from PyPI) and serves the dashboard.
#   docker build -t mpclab . && docker run -p 127.0.0.1:8000:8000 -p 127.0.0.1:8081:8081 mpclab

# ---- build: the wheel, from only what the build reads (see .dockerignore)
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY core ./core
COPY app ./app
COPY static ./static
COPY urdf ./urdf
COPY benchmarks ./benchmarks
# pyproject's build-system (setuptools >= 77) is fetched into an isolated build environment
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

# ---- runtime: the installed package only, no source tree
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# a C compiler: the controllers' and the plant's CasADi functions are compiled on first use
# (without one they run in CasADi's virtual machine, slower)
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir /wheels/mpclab-*.whl && rm -rf /wheels
RUN useradd --create-home mpclab
USER mpclab
WORKDIR /home/mpclab

EXPOSE 8000 8081
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=4)"]
# Inside the container the servers must listen on all interfaces to be reachable.
CMD ["mpclab", "serve", "--host", "0.0.0.0", "--port", "8000", "--viser-port", "8081"]
