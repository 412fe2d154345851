# boxpush on Kubernetes: the base of both overlays (plain and tls).
#
#   kubectl create namespace boxpush
#   kubectl -n boxpush create secret generic boxpush-token --from-file=token=./token.txt
#   kubectl apply -k deploy/k8s/overlays/plain        # or overlays/tls (see its kustomization)
#
# No secret is committed: the token Secret is made by hand (above), so re-applying the
# manifests never overwrites it. Set the image with `kustomize edit set image` in an overlay
# or here (an immutable tag or a digest).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: boxpush
labels:
  - pairs: {app.kubernetes.io/name: boxpush}
    includeSelectors: false
resources:
  - namespace.yaml
  - runs-pvc.yaml
  - learner.yaml
  - learner-service.yaml
  - actors.yaml
  - network-policy.yaml
  - actors-network-policy.yaml
images:
  - name: boxpush
    newName: registry.example.com/boxpush
    newTag: "0.1.0"
