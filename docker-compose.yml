# hvwatch on docker: `docker compose up --build --scale worker=3`; the load test with
# `docker compose --profile loadtest up --build`. Tokens come from the environment (or .env): required.
name: hvwatch

x-service-env: &service-env
  # the bundled Redis; or an existing Redis Cluster: HVWATCH_REDIS_URL=redis://<any node>:6379/0
  # with HVWATCH_REDIS_CLUSTER=1 (README, "Scaling out")
  HVWATCH_REDIS_URL: ${HVWATCH_REDIS_URL:-redis://redis:6379/0}
  HVWATCH_REDIS_CLUSTER: ${HVWATCH_REDIS_CLUSTER:-0}
  # no default tokens: a published port with a well-known token is an open door (compose refuses to
  # start without them; put them in .env). A CAV token may be bound to the cav_ids it posts as,
  # token@cav-id|cav-id|prefix* (tokA@cav-1|cav-2,tokB@fleet-a/*); a bare token may post as any
  # (README, "The API"). With bound tokens, give the load test a bare one: HVWATCH_LOADTEST_CAV_TOKEN
  HVWATCH_CAV_TOKENS: ${HVWATCH_CAV_TOKENS:?set HVWATCH_CAV_TOKENS (comma-separated CAV tokens)}
  HVWATCH_SUBSCRIBER_TOKENS: ${HVWATCH_SUBSCRIBER_TOKENS:?set HVWATCH_SUBSCRIBER_TOKENS (comma-separated)}
  HVWATCH_SCENARIO: ${HVWATCH_SCENARIO:-highway}
  HVWATCH_PREDICTOR: ${HVWATCH_PREDICTOR:-meatp}
  HVWATCH_DETECTOR: ${HVWATCH_DETECTOR:-cusum}
  HVWATCH_ALPHA: ${HVWATCH_ALPHA:-0.001}
  HVWATCH_NOISE_LEVEL: ${HVWATCH_NOISE_LEVEL:-0}
  HVWATCH_PARTITIONS: ${HVWATCH_PARTITIONS:-16}
  # overload: shed region steps older than this many seconds to stay at real time (0: never; README,
  # "Scaling out")
  HVWATCH_WORKER_MAX_LAG_S: ${HVWATCH_WORKER_MAX_LAG_S:-0}
  # messages per second one cav_id may post to one API process (a CAV shares at 10 Hz; beyond: 429,
  # nothing stored); 0: no limit. On here, where the port is published; `hvwatch up` leaves it off.
  # The load test below runs at realtime (10 Hz per CAV); a --rate max run needs it off
  HVWATCH_CAV_MAX_MESSAGES_PER_S: ${HVWATCH_CAV_MAX_MESSAGES_PER_S:-30}
  # the subscriber token only in a header or the bearer.<token> subprotocol, never in a URL (access
  # logs keep URLs); 1 accepts ?token= too
  HVWATCH_WS_QUERY_TOKEN: ${HVWATCH_WS_QUERY_TOKEN:-0}
  # GET /v1/targets/{id}: any tracked HV's latest position ('all'), or only targets with an alarm
  # ('alarmed': data minimisation; the load test's catch-up poll then waits out its drain timeout)
  HVWATCH_TARGETS_LOOKUP: ${HVWATCH_TARGETS_LOOKUP:-all}
  # one alarm per episode: a target's alarm less than this many seconds after its previous one is
  # counted, not published (0: every alarm, a target alarming at every step over the threshold)
  HVWATCH_ALARM_EPISODE_GAP_S: ${HVWATCH_ALARM_EPISODE_GAP_S:-0}

services:
  redis:
    image: redis:7.2
    # nothing on disk (privacy by design, README): an AOF or RDB file would keep raw positions after
    # their TTL, until the next rewrite. A restart loses the windows (15 s of data) and the detector
    # states (targets start their statistic again); turn AOF on only with that trade-off in mind.
    # A memory cap below the host's, and noeviction, the only policy the service can run on: an
    # evicted replay guard, state or due entry breaks exactly-once silently, where a full Redis
    # refuses writes (the API answers 503, the workers wait) until the TTLs free memory (README,
    # "Scaling out"). Size it: README, "Privacy by design" lists what is kept and for how long.
    command: ["redis-server", "--appendonly", "no", "--save", "", "--hz", "100",
              "--maxmemory", "${HVWATCH_REDIS_MAXMEMORY:-2gb}", "--maxmemory-policy", "noeviction"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api:
    build: .
    image: hvwatch:latest
    command: ["hvwatch", "api", "--host", "0.0.0.0", "--port", "8000"]
    environment: *service-env
    ports:
      - "8000:8000"
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3).status != 200)"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 20s
    restart: unless-stopped

  worker:
    # no container_name and no ports, so `--scale worker=N` works; partitions are spread by lease
    build: .  # the api's image (cached): without a build of its own, compose would try to pull it
    image: hvwatch:latest
    command: ["hvwatch", "worker"]
    environment: *service-env
    depends_on:  # Redis only: a worker needs nothing from the API
      redis:
        condition: service_healthy
    healthcheck:
      # healthy while this container's worker keeps its heartbeat in hv:workers fresh (a Python start
      # with the settings costs ~0.6 s of CPU: every 30 s, not 10, about 2 % of a core)
      test: ["CMD", "python", "-c",
             "import os, sys, time; from services import keys, redis_client; from services.settings import Settings; r = redis_client.sync_client(Settings()); host = os.uname().nodename; now = time.time() * 1000; sys.exit(0 if any(n.decode().startswith(host + '-') and now - s < 10000 for n, s in r.zrange(keys.WORKERS, 0, -1, withscores=True)) else 1)"]
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 30s
    stop_grace_period: 30s
    restart: unless-stopped

  loadtest:
    profiles: ["loadtest"]
    build:
      context: .
      args:
        EXTRAS: sim
    image: hvwatch-loadtest:latest
    command: ["hvwatch", "loadtest", "--scenario", "highway", "--minutes", "5", "--rate", "realtime",
              "--gateway", "--url", "http://api:8000",
              # ONE bare token each (the service's variables may list several, comma-separated, and
              # a bound CAV token, token@..., is not what a client sends; it plays many CAVs)
              "--token", "${HVWATCH_LOADTEST_CAV_TOKEN:-${HVWATCH_CAV_TOKENS}}",
              "--sub-token", "${HVWATCH_LOADTEST_SUB_TOKEN:-${HVWATCH_SUBSCRIBER_TOKENS}}",
              "--json", "/home/hvwatch/reports/loadtest.json"]
    # the report: `docker compose cp loadtest:/home/hvwatch/reports/loadtest.json .`
    volumes:
      - loadtest-reports:/home/hvwatch/reports
    depends_on:
      api:
        condition: service_healthy
      worker:
        condition: service_healthy

volumes:
  loadtest-reports:
