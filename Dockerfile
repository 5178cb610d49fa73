FROM python:3.11-slim

RUN apt-get update && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /srv/mpclab
COPY pyproject.toml README.md LICENSE ./
COPY core ./core
COPY app ./app
COPY static ./static
COPY urdf ./urdf
# editable: core/, app/, static/ and urdf/ stay side by side, as in the repository
RUN pip install --no-cache-dir -e .

EXPOSE 8000 8081
# Inside the container the servers must listen on all interfaces to be reachable.
CMD ["mpclab", "serve", "--host", "0.0.0.0", "--port", "8000", "--viser-port", "8081"]
