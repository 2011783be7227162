# The compose demo: the device emulator (the simulated stage behind a controller board's wire
# protocol, on its own clock as a real board is) and the console driving it over TCP, as two
# services of one image.
#
#   docker compose -f docker/compose.yaml up        (or docker-compose, v1.29+)
#
# then open http://localhost:8000. Both services use the host's network (Linux): the console
# listens on 127.0.0.1 only, which needs no token. To serve other machines, set a token and a
# host, e.g. PIEZO_CONSOLE_TOKEN=$(openssl rand -hex 16) PIEZO_CONSOLE_HOST=0.0.0.0; every
# state-changing request then needs "Authorization: Bearer <token>" (the page asks for it).
# PIEZO_CONSOLE_PORT and PIEZO_EMULATOR_PORT move the two ports (8000 and 7700).
#
# The ioc service serves the stage on EPICS Channel Access as the motor record PZ:x (on
# 127.0.0.1 port 5064, a client of the console's API): e.g. `caget PZ:x.RBV`, or Bluesky with
# ophyd's EpicsMotor("PZ:x"). PIEZO_IOC_PREFIX, EPICS_CA_SERVER_PORT and PIEZO_IOC_INTERFACES
# (e.g. 0.0.0.0 for the lab's network) change it.

x-image: &image
  build:
    context: ..
    dockerfile: docker/Dockerfile
    network: host  # pip and the npm registry, from inside the build
  image: piezo-vcm-console:latest
  network_mode: host
  init: true

services:
  emulator:
    <<: *image
    command:
      - piezo-console
      - emulator
      - --host=127.0.0.1
      - --port=${PIEZO_EMULATOR_PORT:-7700}
      - --realtime
    # A board keeps its own clock: real-time priority and locked memory where the host allows.
    cap_add: [SYS_NICE, IPC_LOCK]
    healthcheck:
      test:
        - CMD
        - python3
        - -c
        - "import socket; socket.create_connection(('127.0.0.1', ${PIEZO_EMULATOR_PORT:-7700}), 3).close()"
      interval: 2s
      timeout: 4s
      retries: 15

  console:
    <<: *image
    command:
      - piezo-console
      - serve
      - --stage=tcp://127.0.0.1:${PIEZO_EMULATOR_PORT:-7700}
      - --host=${PIEZO_CONSOLE_HOST:-127.0.0.1}
      - --port=${PIEZO_CONSOLE_PORT:-8000}
      - --data-dir=/data
    # The control loop's process asks for SCHED_FIFO and locked memory (it starts without).
    cap_add: [SYS_NICE, IPC_LOCK]
    environment:
      PIEZO_CONSOLE_TOKEN: ${PIEZO_CONSOLE_TOKEN:-}
      PIEZO_CONSOLE_PORT: ${PIEZO_CONSOLE_PORT:-8000}
    volumes:
      - console-data:/data
    depends_on:
      emulator:
        condition: service_healthy
    restart: on-failure

  ioc:
    <<: *image
    command:
      - piezo-console
      - ioc
      - --prefix=${PIEZO_IOC_PREFIX:-PZ:}
      - --console=http://127.0.0.1:${PIEZO_CONSOLE_PORT:-8000}
      - --interfaces=${PIEZO_IOC_INTERFACES:-127.0.0.1}
    environment:
      PIEZO_CONSOLE_TOKEN: ${PIEZO_CONSOLE_TOKEN:-}
      EPICS_CA_SERVER_PORT: ${EPICS_CA_SERVER_PORT:-5064}  # caproto serves TCP and UDP here
    depends_on:
      console:
        condition: service_healthy
    restart: on-failure

volumes:
  console-data:
