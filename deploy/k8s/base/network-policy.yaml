# Only the actors, and pods of a namespace labelled boxpush.io/policy-client=true (callers of
# Policy.Act), reach the learner's port. The probes run inside the learner's container.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: boxpush-learner-ingress
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/component: learner}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/component: actor}
        - namespaceSelector:
            matchLabels: {boxpush.io/policy-client: "true"}
      ports:
        - {protocol: TCP, port: 50051}
