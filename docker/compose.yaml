# A zflock demo: router, recorder, world and 15 robot services on one Docker network.
#
#   docker-compose -f docker/compose.yaml up --build          # runs paper-free in lockstep
#   ZFLOCK_RUN=demo2 docker-compose -f docker/compose.yaml up  # a new run id for each run
#   docker-compose -f docker/compose.yaml run --rm analyze    # goals from the recording
#
# Every node is a Zenoh client of the router (multicast scouting stays off: zflock's default).
# A client cannot start before the router listens, so nodes restart on failure until it does;
# once the world says done, robots and recorder exit 0 and stay down. The recording lands in
# the `runs` volume as <run>.mcap. Only the world reads the scenario; robots and recorder ask
# it over Zenoh (`world/scenario`). Only 15 robots: the built-in scenario's count (use a scenario
# file with another count and add or remove robot services to match).

x-node: &node
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: zflock:latest
  restart: on-failure
  depends_on: [router]
  volumes:
    - runs:/runs

services:
  router:
    image: zflock:latest
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["router", "-l", "tcp/0.0.0.0:7447"]
  recorder:
    <<: *node
    command: ["record", "--run", "${ZFLOCK_RUN:-demo}", "--out", "/runs/${ZFLOCK_RUN:-demo}.mcap", "-e", "tcp/router:7447"]
  world:
    <<: *node
    depends_on: [router, recorder]
    command: ["world", "${ZFLOCK_SCENARIO:-paper-free}", "--run", "${ZFLOCK_RUN:-demo}", "-e", "tcp/router:7447"]
  analyze:
    image: zflock:latest
    profiles: [tools]
    volumes:
      - runs:/runs
    command: ["analyze", "/runs/${ZFLOCK_RUN:-demo}.mcap"]
  robot0:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "0", "-e", "tcp/router:7447"]
  robot1:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "1", "-e", "tcp/router:7447"]
  robot2:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "2", "-e", "tcp/router:7447"]
  robot3:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "3", "-e", "tcp/router:7447"]
  robot4:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "4", "-e", "tcp/router:7447"]
  robot5:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "5", "-e", "tcp/router:7447"]
  robot6:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "6", "-e", "tcp/router:7447"]
  robot7:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "7", "-e", "tcp/router:7447"]
  robot8:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "8", "-e", "tcp/router:7447"]
  robot9:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "9", "-e", "tcp/router:7447"]
  robot10:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "10", "-e", "tcp/router:7447"]
  robot11:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "11", "-e", "tcp/router:7447"]
  robot12:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "12", "-e", "tcp/router:7447"]
  robot13:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "13", "-e", "tcp/router:7447"]
  robot14:
    <<: *node
    command: ["agent", "--run", "${ZFLOCK_RUN:-demo}", "--id", "14", "-e", "tcp/router:7447"]

volumes:
  runs:
