# An existing SoundSpaces 1.0 tree (real Matterport3D / Replica data) instead of the generated one, for the stack:
#   SAAVN_DATA_DIR=/srv/soundspaces SAAVN_DATASET=mp3d SAAVN_PRESET=paper SAAVN_MISSING_RIRS=error \
#     docker stack deploy -c deploy/docker-stack.yml -c deploy/docker-stack.data.yml saavn
# The tree (binaural_rirs/, metadata/, sounds/, ... — docs/data.md) is bind-mounted read-only at /data/<preset> on
# every node that runs a learner, worker or evaluator task: the same path must hold it on each of those nodes.
# The `data` task checks the tree instead of generating one (`saavn data check`: one line per problem, non-zero exit).
version: "3.8"

x-real-data: &real_data
  environment:
    SAAVN_DATA_EXTERNAL: "1"
  volumes:
    - {type: bind, source: "${SAAVN_DATA_DIR:?set SAAVN_DATA_DIR to the SoundSpaces tree}", target: "/data/${SAAVN_PRESET:-tiny}", read_only: true}

services:
  data:
    <<: *real_data
    command: ["saavn data check --data-root /data/${SAAVN_PRESET:-tiny} --dataset ${SAAVN_DATASET:-mp3d} --rir-sample 20"]
  learner: *real_data
  sim_worker: *real_data
  evaluator: *real_data
