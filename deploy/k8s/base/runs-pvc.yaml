# The run folder: config.json, metrics, checkpoints. ReadWriteOnce and one learner with the
# Recreate strategy, so two learners never write one run folder.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: boxpush-runs
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 5Gi
