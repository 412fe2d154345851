# Plain gRPC inside the cluster (the token still guards every Learner and Policy RPC).
#   kubectl apply -k deploy/k8s/overlays/plain
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
