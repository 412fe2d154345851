# boxpush on Kubernetes: one learner (a Deployment of 1 with a persistent run folder, so a
# rescheduled pod resumes from its last checkpoint) behind a Service, and a horizontally
# scalable Deployment of actors. Push the boxpush:dev image to your registry first.
apiVersion: v1
kind: PersistentVolumeClaim
metadata: {name: boxpush-runs}
spec:
  accessModes: [ReadWriteOnce]
  resources: {requests: {storage: 5Gi}}
---
apiVersion: v1
kind: Secret
metadata: {name: boxpush-token}
stringData: {token: change-me}
---
apiVersion: apps/v1
kind: Deployment
metadata: {name: boxpush-learner, labels: {app: boxpush, role: learner}}
spec:
  replicas: 1
  strategy: {type: Recreate}          # never two learners on one run folder
  selector: {matchLabels: {app: boxpush, role: learner}}
  template:
    metadata: {labels: {app: boxpush, role: learner}}
    spec:
      terminationGracePeriodSeconds: 60   # SIGTERM → final checkpoint
      containers:
        - name: learner
          image: boxpush:dev
          args: ["learner", "--listen", "0.0.0.0:50051", "--scenario", "warehouse", "--algo", "ippo",
                 "--run-dir", "/runs/warehouse-ippo", "--resume", "--quiet"]
          env:
            - name: BOXPUSH_TOKEN
              valueFrom: {secretKeyRef: {name: boxpush-token, key: token}}
          ports: [{containerPort: 50051, name: grpc}]
          readinessProbe: {grpc: {port: 50051}, periodSeconds: 5}
          livenessProbe: {grpc: {port: 50051}, periodSeconds: 10, failureThreshold: 6}
          resources: {requests: {cpu: "1", memory: 1Gi}, limits: {memory: 4Gi}}
          volumeMounts: [{name: runs, mountPath: /runs}]
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: boxpush-runs}
---
apiVersion: v1
kind: Service
metadata: {name: boxpush-learner}
spec:
  selector: {app: boxpush, role: learner}
  ports: [{name: grpc, port: 50051, targetPort: grpc}]
---
apiVersion: apps/v1
kind: Deployment
metadata: {name: boxpush-actor, labels: {app: boxpush, role: actor}}
spec:
  replicas: 4
  selector: {matchLabels: {app: boxpush, role: actor}}
  template:
    metadata: {labels: {app: boxpush, role: actor}}
    spec:
      terminationGracePeriodSeconds: 15   # SIGTERM → flush partial chunk
      containers:
        - name: actor
          image: boxpush:dev
          args: ["actor", "--learner", "http://boxpush-learner:50051", "--envs", "32"]
          env:
            - name: BOXPUSH_TOKEN
              valueFrom: {secretKeyRef: {name: boxpush-token, key: token}}
          resources: {requests: {cpu: "1", memory: 256Mi}, limits: {memory: 1Gi}}
