# The chaos soak's containers (deploy/chaos.py adds this file): its account reads every ack
# and every learner start from the containers' logs, so they are kept whole. A daemon's own
# rotation (10 MB x 3 files is a common default) drops the first part of a long soak.
services:
  learner:
    logging:
      driver: json-file
      options: {max-size: "2g", max-file: "1"}
  actor:
    logging:
      driver: json-file
      options: {max-size: "2g", max-file: "1"}
