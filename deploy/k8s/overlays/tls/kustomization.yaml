# TLS between actors and learner. Make the certificates with the learner's Service name in
# them (127.0.0.1 is for the probes, which run inside the learner's container):
#   boxpush certs --out certs --hosts boxpush-learner,boxpush-learner.boxpush.svc,localhost,127.0.0.1
#   kubectl -n boxpush create secret generic boxpush-tls \
#     --from-file=server.pem=certs/server.pem --from-file=server-key.pem=certs/server-key.pem
#   kubectl -n boxpush create secret generic boxpush-ca --from-file=ca.pem=certs/ca.pem
#   kubectl apply -k deploy/k8s/overlays/tls
# The learner gets its key; the actors get the CA only.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - path: learner-tls.yaml
  - path: actors-tls.yaml
