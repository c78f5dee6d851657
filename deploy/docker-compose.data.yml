# An existing SoundSpaces 1.0 tree (real Matterport3D / Replica data) instead of the generated one:
#   SAAVN_DATA_DIR=/srv/soundspaces SAAVN_DATASET=mp3d SAAVN_PRESET=paper SAAVN_MISSING_RIRS=error \
#     docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.data.yml up
# The tree (binaural_rirs/, metadata/, sounds/, ... — docs/data.md) is bind-mounted read-only at /data/<preset> for
# the learner, the workers and the evaluator; the one-shot `data` service checks it instead of generating data
# (`saavn data check`: one line per problem and a non-zero exit, so nothing starts on a broken tree).
# SAAVN_MISSING_RIRS=error makes a missing RIR file stop the run instead of playing silence.

x-real-data: &real_data
  volumes:
    - "${SAAVN_DATA_DIR:?set SAAVN_DATA_DIR to the SoundSpaces tree}:/data/${SAAVN_PRESET:-tiny}:ro"

services:
  data:
    <<: *real_data
    command: ["saavn data check --data-root /data/${SAAVN_PRESET:-tiny} --dataset ${SAAVN_DATASET:-mp3d} --rir-sample 20"]
  learner: *real_data
  sim_worker: *real_data
  evaluator: *real_data
