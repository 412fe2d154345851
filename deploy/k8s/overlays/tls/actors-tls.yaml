apiVersion: batch/v1
kind: Job
metadata:
  name: boxpush-actors
spec:
  template:
    spec:
      containers:
        - name: actor
          args: ["actor", "--learner", "https://boxpush-learner:50051",
                 "--id", "actor-$(JOB_COMPLETION_INDEX)",
                 "--token-file", "/secrets/token/token", "--tls-ca", "/ca/ca.pem"]
          volumeMounts:
            - {name: ca, mountPath: /ca, readOnly: true}
      volumes:
        - name: ca
          secret: {secretName: boxpush-ca, defaultMode: 0444}
