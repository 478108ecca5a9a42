#!/usr/bin/env bash
# Start the real services the tests need when they do not answer (CI on a fresh machine).
set -u
redis_up() { (exec 3<>/dev/tcp/127.0.0.1/6379 && printf 'PING\r\n' >&3 && head -c 5 <&3 | grep -q PONG) 2>/dev/null; }
if ! redis_up; then
  if ! command -v redis-server >/dev/null 2>&1; then
    echo "redis-server not found: installing Debian's redis-server" >&2
    (apt-get update -qq && apt-get install -y -qq redis-server) >/dev/null 2>&1 || true
  fi
  if command -v redis-server >/dev/null 2>&1; then
    mkdir -p /tmp/koopline-redis
    redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save "" --appendonly no \
      --dir /tmp/koopline-redis --logfile /tmp/koopline-redis/redis.log
    for _ in $(seq 50); do redis_up && break; sleep 0.1; done
  fi
fi
if redis_up; then echo "redis: up on 127.0.0.1:6379"; else echo "redis: NOT available (Redis tests will fail)" >&2; fi
