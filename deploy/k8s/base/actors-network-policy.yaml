# The actors accept no connections, and reach only the learner's port and the cluster's DNS.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: boxpush-actors
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/component: actor}
  policyTypes: [Ingress, Egress]
  ingress: []
  egress:
    - to:
        - podSelector:
            matchLabels: {app.kubernetes.io/component: learner}
      ports:
        - {protocol: TCP, port: 50051}
    - to:
        - namespaceSelector: {}
      ports:
        - {protocol: UDP, port: 53}
        - {protocol: TCP, port: 53}
