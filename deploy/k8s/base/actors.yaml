# The actors: an Indexed Job, so actor i is `actor-i` on every restart and takes over its own
# session. An actor exits 0 when the learner says the run is complete, which completes its
# index; a crash restarts the container in place (restartPolicy OnFailure).
apiVersion: batch/v1
kind: Job
metadata:
  name: boxpush-actors
  labels: {app.kubernetes.io/component: actor}
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimit: 40
  template:
    metadata:
      labels: {app.kubernetes.io/component: actor}
    spec:
      restartPolicy: OnFailure
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 15   # SIGTERM: flush the partial chunk
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
        fsGroup: 65532                    # the token Secret's files are group-readable (0440)
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: actor
          image: boxpush
          imagePullPolicy: IfNotPresent
          args: ["actor", "--learner", "http://boxpush-learner:50051",
                 "--id", "actor-$(JOB_COMPLETION_INDEX)",
                 "--token-file", "/secrets/token/token"]
          env:
            - name: JOB_COMPLETION_INDEX
              valueFrom:
                fieldRef: {fieldPath: "metadata.annotations['batch.kubernetes.io/job-completion-index']"}
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "1", memory: 1Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: token, mountPath: /secrets/token, readOnly: true}
      volumes:
        - name: token
          secret: {secretName: boxpush-token, defaultMode: 0440}
