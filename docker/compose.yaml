# bapcast on three hosts: a Zenoh router, the encoder and a decoder, each in its own container
# on one user-defined network; encoder and decoder reach each other only through the router.
#   docker compose -f docker/compose.yaml up --build     then open http://127.0.0.1:8080/
# See docs/deploy.md. Commands are JSON lists (tests/e2e/test_deploy.py runs them through the CLI).
services:
  router:
    build: { context: .., dockerfile: docker/Dockerfile.router }
    command: ["bapcast", "router", "--listen", "tcp/0.0.0.0:7447"]
    restart: unless-stopped
    networks: [bapcast]
  encoder:
    build: { context: .., dockerfile: docker/Dockerfile.encoder }
    command: ["bapcast", "encode", "--connect", "tcp/router:7447", "--stream", "studio"]
    depends_on: [router]
    restart: unless-stopped
    volumes: ["studio-cache:/root/.cache/bapcast"]
    networks: [bapcast]
  decoder:
    build: { context: .., dockerfile: docker/Dockerfile.decoder }
    command: ["bapcast", "decode", "--connect", "tcp/router:7447", "--stream", "studio", "--http", "0.0.0.0:8080"]
    depends_on: [router]
    restart: unless-stopped
    ports: ["127.0.0.1:8080:8080"]
    networks: [bapcast]
networks:
  bapcast: { driver: bridge }
volumes:
  studio-cache: {}
