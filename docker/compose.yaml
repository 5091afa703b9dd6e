# Encoder and decoder on a user-defined network (the router service comes with issue 7).
services:
  encoder:
    build: { context: .., dockerfile: docker/Dockerfile.encoder }
    networks: [bapcast]
  decoder:
    build: { context: .., dockerfile: docker/Dockerfile.decoder }
    depends_on: [encoder]
    ports: ["127.0.0.1:8080:8080"]
    networks: [bapcast]
networks:
  bapcast: {}
