apiVersion: v1
kind: Service
metadata:
  name: boxpush-learner
spec:
  selector: {app.kubernetes.io/component: learner}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
