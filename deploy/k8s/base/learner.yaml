# The learner trains to its budget, then keeps serving the final policy (--serve-after-done):
# it reports SERVING, answers Policy.Act, and refuses chunks with RejectReason RUN_COMPLETE,
# which ends the actors' Job. A Deployment that exited at the end of its budget would be
# restarted, find the finished run and exit again, forever (CrashLoopBackOff).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: boxpush-learner
  labels: {app.kubernetes.io/component: learner}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/component: learner}
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 60   # SIGTERM: drain the queue, train it, checkpoint
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
        fsGroup: 65532                    # the run volume and the Secrets' files (0440) are its group's
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: learner
          image: boxpush
          imagePullPolicy: IfNotPresent
          args: ["learner", "--listen", "0.0.0.0:50051", "--scenario", "warehouse",
                 "--run-dir", "/runs/warehouse", "--resume", "--serve-after-done",
                 "--token-file", "/secrets/token/token", "--quiet"]
          ports:
            - {name: grpc, containerPort: 50051}
          startupProbe:
            exec: {command: ["/boxpush", "health", "--addr", "http://127.0.0.1:50051"]}
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            exec: {command: ["/boxpush", "health", "--addr", "http://127.0.0.1:50051"]}
            periodSeconds: 10
          livenessProbe:
            exec: {command: ["/boxpush", "health", "--addr", "http://127.0.0.1:50051"]}
            periodSeconds: 20
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {cpu: "2", memory: 4Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: runs, mountPath: /runs}
            - {name: token, mountPath: /secrets/token, readOnly: true}
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: boxpush-runs}
        - name: token
          secret: {secretName: boxpush-token, defaultMode: 0440}
