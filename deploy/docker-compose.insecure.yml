# Opt-out of the bus security: plain TCP, no certificates, no access-control list. Anyone who reaches port 7447 can
# read the run's traffic and forge chunks, weights and Control messages; each bus service logs one warning line.
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.insecure.yml up --build
x-insecure: &insecure
  environment:
    SAAVN_CERTS: ""
    SAAVN_INSECURE: "1"

services:
  router:
    <<: *insecure
  learner:
    <<: *insecure
  sim_worker:
    <<: *insecure
  evaluator:
    <<: *insecure
