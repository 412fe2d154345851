apiVersion: apps/v1
kind: Deployment
metadata:
  name: boxpush-learner
spec:
  template:
    spec:
      containers:
        - name: learner
          env:
            - {name: BOXPUSH_TLS_CERT, value: /certs/server.pem}
            - {name: BOXPUSH_TLS_KEY, value: /certs/server-key.pem}
          startupProbe:
            exec: {command: ["/boxpush", "health", "--addr", "https://127.0.0.1:50051", "--tls-ca", "/ca/ca.pem"]}
          readinessProbe:
            exec: {command: ["/boxpush", "health", "--addr", "https://127.0.0.1:50051", "--tls-ca", "/ca/ca.pem"]}
          livenessProbe:
            exec: {command: ["/boxpush", "health", "--addr", "https://127.0.0.1:50051", "--tls-ca", "/ca/ca.pem"]}
          volumeMounts:
            - {name: tls, mountPath: /certs, readOnly: true}
            - {name: ca, mountPath: /ca, readOnly: true}
      volumes:
        - name: tls
          secret: {secretName: boxpush-tls, defaultMode: 0440}
        - name: ca
          secret: {secretName: boxpush-ca, defaultMode: 0444}
