# zee as containers: a Zenoh router and the services, every service a Zenoh client of the router.
#
#   docker compose up -d --build     # then: docker compose ps (health), docker compose logs -f router
#
# The router is eclipse/zenoh's zenohd with deploy/router-acl.json5: user/password authentication
# and access control (only the commander may put set-points, each HAL only its own hand's state).
# No password lives in the repository: the one-shot `secrets` service generates them into the
# `secrets` volume on the first `up` (one per user of the ACL's subjects) and keeps them afterwards;
# ZEE_PASSWORD_<USER> in the environment (e.g. ZEE_PASSWORD_HAL_LEFT) sets one instead. Hands on other
# machines join the same key space by connecting to this router's port 7447 (see deploy/README.md).
#
# Every zee service is one image (Dockerfile) and gets its Zenoh session from the environment
# zee.bus reads: ZEE_MODE / ZEE_CONNECT, and ZEE_ZENOH_CONFIG for its credentials (/secrets/clients/).
# Health checks ask the bus, not the process: a service is healthy when its liveliness token
# (zee/<hand>/alive/<service>) is visible through the router (`python -m zee.fleet health`).

name: zee

x-zee: &zee
  build: .
  image: zee:local
  restart: unless-stopped
  init: true  # forwards SIGTERM to Python, which closes its Zenoh session cleanly
  depends_on: [router]

services:
  secrets:
    build: .
    image: zee:local
    restart: "no"
    command: ["python", "-m", "zee.credentials", "/secrets", "--acl", "/deploy/router-acl.json5"]
    environment:
      ZEE_PASSWORD_COMMANDER: ${ZEE_PASSWORD_COMMANDER:-}
      ZEE_PASSWORD_EXTRACTOR: ${ZEE_PASSWORD_EXTRACTOR:-}
      ZEE_PASSWORD_RECORDER: ${ZEE_PASSWORD_RECORDER:-}
      ZEE_PASSWORD_OPERATOR: ${ZEE_PASSWORD_OPERATOR:-}
      ZEE_PASSWORD_HAL_LEFT: ${ZEE_PASSWORD_HAL_LEFT:-}
      ZEE_PASSWORD_HAL_RIGHT: ${ZEE_PASSWORD_HAL_RIGHT:-}
    volumes:
      - ./deploy/router-acl.json5:/deploy/router-acl.json5:ro
      - secrets:/secrets

  router:
    # Pinned to the zenoh version the Python services use (eclipse-zenoh in pyproject.toml).
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    depends_on:
      secrets:
        condition: service_completed_successfully
    # --rest-http-port none: zenohd's REST plugin would publish through the router's own session,
    # which no access-control rule sees.
    command: ["-c", "/etc/zenoh/router-acl.json5", "--rest-http-port", "none"]
    volumes:
      - ./deploy/router-acl.json5:/etc/zenoh/router-acl.json5:ro
      - secrets:/etc/zenoh/secrets:ro
    ports:
      - "7447:7447"  # for hands and clients on other hosts
    environment:
      RUST_LOG: info

  extractor:
    <<: *zee
    command:
      - python
      - -m
      - services.extractor.service
      - left=/hands/five_finger/five_finger.urdf,/hands/five_finger/five_finger.srdf
      - right=/hands/three_finger/three_finger.urdf,/hands/three_finger/three_finger.srdf
      - --catalogs
      - /catalogs
    environment:
      ZEE_MODE: client
      ZEE_CONNECT: tcp/router:7447
      ZEE_ZENOH_CONFIG: /secrets/clients/extractor.json5
    volumes:
      - secrets:/secrets:ro
      - ./zee/hands:/hands:ro  # hand descriptions: put your own URDF/SRDF directory here
      - catalogs:/catalogs     # extracted catalogs, kept across restarts (re-extracted if the files change)
    healthcheck:
      test: ["CMD", "python", "-m", "zee.fleet", "health", "--service", "extractor", "--hand", "left"]
      interval: 30s
      timeout: 10s
      start_period: 60s

  commander:
    <<: *zee
    # The control loop runs under SCHED_FIFO (steady set-point periods on a busy host); SYS_NICE is
    # the one capability that needs. Without it the commander logs so and runs at normal priority.
    command: ["python", "-m", "services.commander.service", "--rt-priority", "10"]
    cap_add: [SYS_NICE]
    environment:
      ZEE_MODE: client
      ZEE_CONNECT: tcp/router:7447
      ZEE_ZENOH_CONFIG: /secrets/clients/commander.json5
    volumes:
      - secrets:/secrets:ro
    healthcheck:
      # The commander declares its token per hand once it holds the hand's model and catalog.
      test: ["CMD", "python", "-m", "zee.fleet", "health", "--service", "commander", "--hand", "left"]
      interval: 30s
      timeout: 10s
      start_period: 60s

  recorder:
    <<: *zee
    command: ["zee", "record", "--output", "/logs"]
    environment:
      ZEE_MODE: client
      ZEE_CONNECT: tcp/router:7447
      ZEE_ZENOH_CONFIG: /secrets/clients/recorder.json5
    volumes:
      - secrets:/secrets:ro
      - logs:/logs  # MCAP logs: `docker compose cp recorder:/logs ./logs` to open them in Foxglove
    healthcheck:
      # The recorder has no liveliness token; its status queryable answering is the sign of life.
      test: ["CMD", "python", "-m", "zee.fleet", "health", "--query", "zee/@recorder/status"]
      interval: 30s
      timeout: 10s
      start_period: 30s

  hal-left:
    <<: *zee
    command:
      - python
      - -m
      - services.hal_dummy.service
      - left=/hands/five_finger/five_finger.urdf,/hands/five_finger/five_finger.srdf
      - --rt-priority
      - "10"
    cap_add: [SYS_NICE]  # the HAL loop under SCHED_FIFO, as the commander's control loop
    environment:
      ZEE_MODE: client
      ZEE_CONNECT: tcp/router:7447
      ZEE_ZENOH_CONFIG: /secrets/clients/hal-left.json5
    volumes:
      - secrets:/secrets:ro
      - ./zee/hands:/hands:ro
    healthcheck:
      test: ["CMD", "python", "-m", "zee.fleet", "health", "--service", "hal", "--hand", "left"]
      interval: 30s
      timeout: 10s
      start_period: 30s

  hal-right:
    <<: *zee
    command:
      - python
      - -m
      - services.hal_dummy.service
      - right=/hands/three_finger/three_finger.urdf,/hands/three_finger/three_finger.srdf
      - --rt-priority
      - "10"
    cap_add: [SYS_NICE]  # the HAL loop under SCHED_FIFO, as the commander's control loop
    environment:
      ZEE_MODE: client
      ZEE_CONNECT: tcp/router:7447
      ZEE_ZENOH_CONFIG: /secrets/clients/hal-right.json5
    volumes:
      - secrets:/secrets:ro
      - ./zee/hands:/hands:ro
    healthcheck:
      test: ["CMD", "python", "-m", "zee.fleet", "health", "--service", "hal", "--hand", "right"]
      interval: 30s
      timeout: 10s
      start_period: 30s

volumes:
  catalogs:
  logs:
  secrets:  # generated passwords and client files: `docker compose cp secrets:/secrets ./secrets` to fetch them
